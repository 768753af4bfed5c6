//! Learned parameters of a network, keyed by layer name, each layer's blobs in Caffe order
//! (see [`crate::graph::LayerKind`] for the order of each layer type).

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::NetError;
use crate::graph::{LayerKind, NetDef};
use crate::limits::{MAX_SAFETENSORS_HEADER, MAX_WEIGHTS_BYTES, read_capped};
use crate::shapes::BlobShapes;

/// A dense f32 tensor in row-major order (Caffe / PyTorch layout, e.g. OIHW for kernels).
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Its dimensions, outermost first.
    pub shape: Vec<usize>,
    /// Its values, row-major.
    pub data: Vec<f32>,
}

impl Tensor {
    /// Number of values the shape calls for (saturating: a shape this large is never valid).
    pub fn numel(&self) -> usize {
        self.shape.iter().fold(1usize, |n, &d| n.saturating_mul(d))
    }
}

/// All learned blobs of a network: `layer name -> blobs in Caffe order`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Weights {
    /// Each layer's blobs, by layer name.
    pub layers: BTreeMap<String, Vec<Tensor>>,
}

impl Weights {
    /// The blobs of layer `name`, if it has any.
    pub fn layer(&self, name: &str) -> Option<&[Tensor]> {
        self.layers.get(name).map(Vec::as_slice)
    }
}

// ---------------------------------------------------------------------------------------------
// What a network expects, and loading / checking it

/// The learned blobs one layer expects, in Caffe order.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamSpec {
    /// The layer's name.
    pub layer: String,
    /// Caffe layer type ("Convolution", "BatchNorm", ...).
    pub kind: &'static str,
    /// Its blobs, in Caffe order.
    pub blobs: Vec<BlobSpec>,
    /// For a Scale layer right after a BatchNorm (its bottom was last written by one): that
    /// BatchNorm layer's name. A PyTorch/Lasagne batch-norm's `gamma`/`beta` are stored under it.
    pub after_batchnorm: Option<String>,
}

/// One blob: its role ("weight", "bias", "mean", "variance", "scale_factor", "gamma", "beta")
/// and the shape a network definition implies.
#[derive(Clone, Debug, PartialEq)]
pub struct BlobSpec {
    /// Its role (see above).
    pub role: &'static str,
    /// Its shape.
    pub shape: Vec<usize>,
}

/// The learned blobs of every layer of `net` that has any, in network order.
pub fn param_specs(net: &NetDef, shapes: &BlobShapes) -> Vec<ParamSpec> {
    let mut out = Vec::new();
    let mut last_writer: BTreeMap<&str, usize> = BTreeMap::new();
    for (i, layer) in net.layers.iter().enumerate() {
        let input = shapes.layer_inputs.get(i).and_then(|v| v.first()).copied();
        let c_in = input.map_or(0, |s| s.c);
        let mut after_batchnorm = None;
        let blobs = match &layer.kind {
            LayerKind::Convolution(p) => {
                let mut b = vec![BlobSpec {
                    role: "weight",
                    shape: vec![p.num_output, c_in / p.group.max(1), p.kernel_h, p.kernel_w],
                }];
                if p.bias_term {
                    b.push(BlobSpec { role: "bias", shape: vec![p.num_output] });
                }
                b
            }
            LayerKind::InnerProduct(p) => {
                let mut b = vec![BlobSpec {
                    role: "weight",
                    shape: vec![p.num_output, input.map_or(0, |s| s.len())],
                }];
                if p.bias_term {
                    b.push(BlobSpec { role: "bias", shape: vec![p.num_output] });
                }
                b
            }
            LayerKind::BatchNorm { .. } => vec![
                BlobSpec { role: "mean", shape: vec![c_in] },
                BlobSpec { role: "variance", shape: vec![c_in] },
                BlobSpec { role: "scale_factor", shape: vec![1] },
            ],
            LayerKind::Scale { bias_term } => {
                after_batchnorm = layer
                    .bottoms
                    .first()
                    .and_then(|b| last_writer.get(b.as_str()))
                    .and_then(|&w| net.layers.get(w))
                    .filter(|l| matches!(l.kind, LayerKind::BatchNorm { .. }))
                    .map(|l| l.name.clone());
                let mut b = vec![BlobSpec { role: "gamma", shape: vec![c_in] }];
                if *bias_term {
                    b.push(BlobSpec { role: "beta", shape: vec![c_in] });
                }
                b
            }
            _ => Vec::new(),
        };
        for t in &layer.tops {
            last_writer.insert(t, i);
        }
        if !blobs.is_empty() {
            out.push(ParamSpec {
                layer: layer.name.clone(),
                kind: layer.kind.type_name(),
                blobs,
                after_batchnorm,
            });
        }
    }
    out
}

/// Shapes agree when equal after dropping leading 1s (Caffe's legacy 4-D blobs store a bias as
/// `1x1x1xN` and an inner-product weight as `1x1xOxI`).
pub fn same_shape(found: &[usize], expected: &[usize]) -> bool {
    fn strip(s: &[usize]) -> &[usize] {
        let k = s.iter().take_while(|&&d| d == 1).count().min(s.len().saturating_sub(1));
        s.get(k..).unwrap_or(s)
    }
    strip(found) == strip(expected)
}

fn check_finite(file: &Path, tensor: &str, data: &[f32]) -> Result<(), NetError> {
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(NetError::Tensor {
            file: file.to_owned(),
            tensor: tensor.to_owned(),
            problem: format!(
                "value {} at index {i} is not finite",
                data.get(i).copied().unwrap_or(f32::NAN)
            ),
        });
    }
    Ok(())
}

/// The file and header size limits of a safetensors image (the header length is the first 8
/// bytes, little-endian).
fn check_safetensors_size(bytes: &[u8], file: &Path) -> Result<(), NetError> {
    let too_large = |what: &str, size: u64, limit: u64| NetError::TooLarge {
        file: file.to_owned(),
        what: what.to_owned(),
        size,
        limit,
    };
    if bytes.len() as u64 > MAX_WEIGHTS_BYTES {
        return Err(too_large("safetensors file", bytes.len() as u64, MAX_WEIGHTS_BYTES));
    }
    if let Some(n) = bytes.first_chunk::<8>().map(|b| u64::from_le_bytes(*b))
        && n > MAX_SAFETENSORS_HEADER
    {
        return Err(NetError::WeightsFormat {
            file: file.to_owned(),
            format: "safetensors",
            problem: format!(
                "header length {n} is larger than the limit of {MAX_SAFETENSORS_HEADER} bytes (docs/LIMITS.md)"
            ),
        });
    }
    Ok(())
}

impl Weights {
    /// Read a `.safetensors` file and take from it every blob `net` needs.
    pub fn load_safetensors(path: &Path, net: &NetDef) -> Result<Weights, NetError> {
        let bytes = read_capped(path, MAX_WEIGHTS_BYTES, "safetensors file")?;
        let shapes = net.blob_shapes().map_err(|e| e.in_file(path))?;
        Self::from_safetensors(&bytes, path, net, &shapes)
    }

    /// Take every blob `net` needs from safetensors bytes; `file` names the source in errors.
    ///
    /// Tensor names: `{layer}.weight` and `{layer}.bias` for convolution and inner product;
    /// for BatchNorm `{layer}.mean` (or `.running_mean`), `{layer}.variance` (or `.var`,
    /// `.running_var`, or `.inv_std` converted as `variance = 1 / inv_std^2 - eps`) and an
    /// optional `{layer}.scale_factor` (default 1); for Scale `{layer}.gamma`/`.beta` (or
    /// `.weight`/`.bias`), or, for a Scale right after a BatchNorm `B`, `B.gamma`/`B.beta` (how a
    /// single PyTorch/Lasagne batch-norm maps onto Caffe's BatchNorm + Scale pair). Each name is
    /// also tried with the layer name's `/` written as `.` (`fire2/squeeze1x1` ->
    /// `fire2.squeeze1x1.weight`).
    pub fn from_safetensors(
        bytes: &[u8],
        file: &Path,
        net: &NetDef,
        shapes: &BlobShapes,
    ) -> Result<Weights, NetError> {
        check_safetensors_size(bytes, file)?;
        let st =
            safetensors::SafeTensors::deserialize(bytes).map_err(|e| NetError::WeightsFormat {
                file: file.to_owned(),
                format: "safetensors",
                problem: e.to_string(),
            })?;
        let get = |name: &str, expected: &[usize]| -> Result<Option<Tensor>, NetError> {
            let Ok(view) = st.tensor(name) else { return Ok(None) };
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(NetError::Tensor {
                    file: file.to_owned(),
                    tensor: name.to_owned(),
                    problem: format!("dtype {:?} is not supported (F32 only)", view.dtype()),
                });
            }
            let found = view.shape().to_vec();
            if !same_shape(&found, expected) {
                return Err(NetError::TensorShape {
                    file: file.to_owned(),
                    tensor: name.to_owned(),
                    expected: expected.to_vec(),
                    found,
                });
            }
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            check_finite(file, name, &data)?;
            Ok(Some(Tensor { shape: expected.to_vec(), data }))
        };
        let mut weights = Weights::default();
        for spec in param_specs(net, shapes) {
            let l = &spec.layer;
            let eps = net
                .layers
                .iter()
                .find(|x| &x.name == l)
                .and_then(|x| match x.kind {
                    LayerKind::BatchNorm { eps } => Some(eps),
                    _ => None,
                })
                .unwrap_or(1e-5);
            let mut blobs = Vec::with_capacity(spec.blobs.len());
            for b in &spec.blobs {
                let mut names: Vec<String> = match b.role {
                    "mean" => vec![format!("{l}.mean"), format!("{l}.running_mean")],
                    "variance" => vec![
                        format!("{l}.variance"),
                        format!("{l}.var"),
                        format!("{l}.running_var"),
                    ],
                    "scale_factor" => vec![format!("{l}.scale_factor")],
                    "gamma" => vec![format!("{l}.gamma"), format!("{l}.weight")],
                    "beta" => vec![format!("{l}.beta"), format!("{l}.bias")],
                    role => vec![format!("{l}.{role}")],
                };
                if let Some(bn) = &spec.after_batchnorm {
                    match b.role {
                        "gamma" => names.push(format!("{bn}.gamma")),
                        "beta" => names.push(format!("{bn}.beta")),
                        _ => {}
                    }
                }
                // '/' in Caffe layer names is '.' in PyTorch-style tensor names
                let dotted: Vec<String> =
                    names.iter().filter(|n| n.contains('/')).map(|n| n.replace('/', ".")).collect();
                names.extend(dotted);
                let mut found = None;
                for n in &names {
                    if let Some(t) = get(n, &b.shape)? {
                        found = Some(t);
                        break;
                    }
                }
                if found.is_none() && b.role == "variance" {
                    let n = format!("{l}.inv_std");
                    let n = if st.tensor(&n).is_err() { n.replace('/', ".") } else { n };
                    if let Some(mut t) = get(&n, &b.shape)? {
                        for v in &mut t.data {
                            if *v <= 0.0 {
                                return Err(NetError::Tensor {
                                    file: file.to_owned(),
                                    tensor: n,
                                    problem: format!("inv_std {v} must be positive"),
                                });
                            }
                            *v = (1.0 / (f64::from(*v) * f64::from(*v)) - f64::from(eps)) as f32;
                        }
                        found = Some(t);
                    }
                }
                if found.is_none() && b.role == "scale_factor" {
                    found = Some(Tensor { shape: vec![1], data: vec![1.0] });
                }
                let Some(t) = found else {
                    return Err(NetError::MissingTensor {
                        file: file.to_owned(),
                        layer: l.clone(),
                        tensor: names.join("' or '"),
                        expected: b.shape.clone(),
                    });
                };
                blobs.push(t);
            }
            weights.layers.insert(l.clone(), blobs);
        }
        Ok(weights)
    }

    /// Check that these weights have every blob `net` needs with the right shapes.
    pub fn validate(&self, net: &NetDef, shapes: &BlobShapes, file: &Path) -> Result<(), NetError> {
        for spec in param_specs(net, shapes) {
            let Some(blobs) = self.layer(&spec.layer) else {
                return Err(NetError::MissingLayer {
                    file: file.to_owned(),
                    layer: spec.layer,
                    kind: spec.kind,
                });
            };
            if blobs.len() != spec.blobs.len() {
                return Err(NetError::BlobCount {
                    file: file.to_owned(),
                    layer: spec.layer,
                    expected: spec.blobs.len(),
                    found: blobs.len(),
                });
            }
            for (t, b) in blobs.iter().zip(&spec.blobs) {
                if t.shape != b.shape || t.data.len() != t.numel() {
                    return Err(NetError::TensorShape {
                        file: file.to_owned(),
                        tensor: format!("{}.{}", spec.layer, b.role),
                        expected: b.shape.clone(),
                        found: t.shape.clone(),
                    });
                }
            }
        }
        Ok(())
    }

    /// Seeded random weights for an architecture-only definition (He-uniform kernels, zero
    /// biases, identity batch-norm and scale). Good for `inspect` and `bench` only.
    pub fn seeded_random(net: &NetDef, shapes: &BlobShapes, seed: u64) -> Weights {
        let mut state = seed ^ 0x9E37_79B9_7F4A_7C15;
        let mut next = move || {
            // splitmix64
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            (z >> 40) as f32 / (1u64 << 24) as f32
        };
        let mut weights = Weights::default();
        for spec in param_specs(net, shapes) {
            let blobs = spec
                .blobs
                .iter()
                .map(|b| {
                    let n: usize = b.shape.iter().product();
                    let data = match b.role {
                        "weight" => {
                            let fan_in: usize = b.shape.iter().skip(1).product::<usize>().max(1);
                            let limit = (6.0 / fan_in as f32).sqrt();
                            (0..n).map(|_| (next() * 2.0 - 1.0) * limit).collect()
                        }
                        "variance" | "scale_factor" | "gamma" => vec![1.0; n],
                        _ => vec![0.0; n],
                    };
                    Tensor { shape: b.shape.clone(), data }
                })
                .collect();
            weights.layers.insert(spec.layer, blobs);
        }
        weights
    }

    /// Total number of learned values.
    pub fn num_params(&self) -> usize {
        self.layers.values().flatten().map(|t| t.data.len()).sum()
    }
}
