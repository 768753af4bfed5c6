//! The projection file: safetensors with tensors `mean` (f32, `[input_dim]`), `directions`
//! (f16 or f32, `[output_dim, input_dim]`), `scale` and `variance` (f32, `[output_dim]`), and the
//! metadata keys below. `id` is the first 16 hex digits of the SHA-256 of every other metadata
//! key and every tensor as stored, so a loaded file proves its own integrity.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use sha2::{Digest, Sha256};

use crate::error::{ProjectionError, Result};
use crate::projection::{Kind, Meta, Projection};

/// The `format` metadata value.
pub const FORMAT: &str = "dejavu-projection";
/// The `version` metadata value this build reads and writes.
pub const VERSION: &str = "1";

const NONE: &str = "none";
const SSR: &str = "signed-sqrt";
const L2: &str = "l2";

struct Stored {
    name: &'static str,
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn metadata(p: &Projection) -> BTreeMap<String, String> {
    let m = &p.meta;
    let pairs = [
        ("format", FORMAT.to_string()),
        ("version", VERSION.to_string()),
        ("model", m.model.clone()),
        ("layer", m.layer.clone()),
        ("input_dim", p.input_dim.to_string()),
        ("output_dim", p.output_dim.to_string()),
        ("kind", m.kind.name().to_string()),
        ("training", m.training.clone()),
        ("input_transform", if m.input_sqrt { SSR } else { NONE }.to_string()),
        ("output_transform", if m.output_sqrt { SSR } else { NONE }.to_string()),
        ("whitening", m.whitening.clone()),
        ("output_norm", if m.output_l2 { L2 } else { NONE }.to_string()),
    ];
    pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect()
}

fn tensors(p: &Projection) -> Vec<Stored> {
    let (dtype, bytes) = if p.directions_f16 {
        let b = p.directions.iter().flat_map(|x| half::f16::from_f32(*x).to_le_bytes()).collect();
        (Dtype::F16, b)
    } else {
        (Dtype::F32, f32_bytes(&p.directions))
    };
    vec![
        Stored {
            name: "mean",
            dtype: Dtype::F32,
            shape: vec![p.input_dim],
            bytes: f32_bytes(&p.mean),
        },
        Stored { name: "directions", dtype, shape: vec![p.output_dim, p.input_dim], bytes },
        Stored {
            name: "scale",
            dtype: Dtype::F32,
            shape: vec![p.output_dim],
            bytes: f32_bytes(&p.scale),
        },
        Stored {
            name: "variance",
            dtype: Dtype::F32,
            shape: vec![p.output_dim],
            bytes: f32_bytes(&p.variance),
        },
    ]
}

/// The content id of a projection (see the module docs).
pub(crate) fn content_id(p: &Projection) -> String {
    let mut h = Sha256::new();
    let mut part = |b: &[u8]| {
        h.update((b.len() as u64).to_le_bytes());
        h.update(b);
    };
    part(b"dejavu-projection-id-v1");
    for (k, v) in metadata(p) {
        part(k.as_bytes());
        part(v.as_bytes());
    }
    for t in tensors(p) {
        part(t.name.as_bytes());
        part(format!("{:?}", t.dtype).as_bytes());
        part(&t.shape.iter().flat_map(|d| (*d as u64).to_le_bytes()).collect::<Vec<_>>());
        part(&t.bytes);
    }
    h.finalize().iter().take(8).map(|b| format!("{b:02x}")).collect()
}

impl Projection {
    /// Writes the projection to `path` (through a temporary file renamed into place).
    pub fn save(&self, path: &Path) -> Result<()> {
        let io = |source| ProjectionError::Io { path: path.to_path_buf(), source };
        let stored = tensors(self);
        let views = stored
            .iter()
            .map(|t| {
                TensorView::new(t.dtype, t.shape.clone(), &t.bytes).map(|v| (t.name, v)).map_err(
                    |e| ProjectionError::Format {
                        path: path.to_path_buf(),
                        message: e.to_string(),
                    },
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let mut meta: HashMap<String, String> = metadata(self).into_iter().collect();
        meta.insert("id".into(), self.id.clone());
        let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| {
            ProjectionError::Format { path: path.to_path_buf(), message: e.to_string() }
        })?;
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(".partial");
        let tmp = std::path::PathBuf::from(tmp);
        std::fs::write(&tmp, &bytes).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// Reads and validates a projection file: format and version, every metadata key, every
    /// tensor's type and shape, finite values, and the content id.
    pub fn load(path: &Path) -> Result<Projection> {
        let bytes = std::fs::read(path)
            .map_err(|source| ProjectionError::Io { path: path.to_path_buf(), source })?;
        let format =
            |message: String| ProjectionError::Format { path: path.to_path_buf(), message };
        let st = SafeTensors::deserialize(&bytes).map_err(|e| format(e.to_string()))?;
        let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| format(e.to_string()))?;
        let empty = HashMap::new();
        let meta = header.metadata().as_ref().unwrap_or(&empty);
        let get = |key: &'static str| {
            meta.get(key).ok_or_else(|| ProjectionError::Metadata {
                path: path.to_path_buf(),
                key,
                message: "missing (not a dejavu projection file?)".into(),
            })
        };
        let bad = |key: &'static str, message: String| ProjectionError::Metadata {
            path: path.to_path_buf(),
            key,
            message,
        };
        if get("format")? != FORMAT {
            return Err(bad("format", format!("'{}', expected '{FORMAT}'", get("format")?)));
        }
        if get("version")? != VERSION {
            return Err(bad(
                "version",
                format!("'{}': this build reads version {VERSION}", get("version")?),
            ));
        }
        let dim = |key: &'static str| -> Result<usize> {
            let v = get(key)?;
            v.parse().map_err(|_| bad(key, format!("'{v}' is not a positive integer")))
        };
        let (input_dim, output_dim) = (dim("input_dim")?, dim("output_dim")?);
        let kind = Kind::parse(get("kind")?).ok_or_else(|| {
            bad(
                "kind",
                format!("'{}': expected pca or random-orthogonal", get("kind").map_or("", |s| s)),
            )
        })?;
        let transform = |key: &'static str| -> Result<bool> {
            match get(key)?.as_str() {
                NONE => Ok(false),
                SSR => Ok(true),
                v => Err(bad(key, format!("'{v}': expected {NONE} or {SSR}"))),
            }
        };
        let m = Meta {
            model: get("model")?.clone(),
            layer: get("layer")?.clone(),
            kind,
            training: get("training")?.clone(),
            input_sqrt: transform("input_transform")?,
            output_sqrt: transform("output_transform")?,
            whitening: get("whitening")?.clone(),
            output_l2: match get("output_norm")?.as_str() {
                L2 => true,
                NONE => false,
                v => return Err(bad("output_norm", format!("'{v}': expected {L2} or {NONE}"))),
            },
        };
        let stored_id = get("id")?.clone();
        let tensor =
            |name: &'static str, shape: Vec<usize>, f16_ok: bool| -> Result<(Vec<f32>, bool)> {
                let terr = |message: String| ProjectionError::Tensor {
                    path: path.to_path_buf(),
                    tensor: name,
                    message,
                };
                let t = st.tensor(name).map_err(|e| terr(format!("missing ({e})")))?;
                if t.shape() != shape.as_slice() {
                    return Err(terr(format!(
                        "shape {:?}, expected {shape:?} (from input_dim and output_dim)",
                        t.shape()
                    )));
                }
                match t.dtype() {
                    Dtype::F32 => Ok((
                        t.data()
                            .chunks_exact(4)
                            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                            .collect(),
                        false,
                    )),
                    Dtype::F16 if f16_ok => Ok((
                        t.data()
                            .chunks_exact(2)
                            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                            .collect(),
                        true,
                    )),
                    d => Err(terr(format!(
                        "type {d:?}, expected F32{}",
                        if f16_ok { " or F16" } else { "" }
                    ))),
                }
            };
        let (mean, _) = tensor("mean", vec![input_dim], false)?;
        let (directions, f16) = tensor("directions", vec![output_dim, input_dim], true)?;
        let (scale, _) = tensor("scale", vec![output_dim], false)?;
        let (variance, _) = tensor("variance", vec![output_dim], false)?;
        let p = Projection::from_parts(
            m, input_dim, output_dim, mean, directions, f16, scale, variance, path,
        )?;
        if p.id != stored_id {
            return Err(ProjectionError::IdMismatch {
                path: path.to_path_buf(),
                stored: stored_id,
                computed: p.id,
            });
        }
        Ok(p)
    }
}
