//! Shape inference over a [`NetDef`], with Caffe's rules:
//!
//! - convolution: `out = floor((in + 2 pad - k) / stride) + 1`;
//! - pooling: `out = ceil((in + 2 pad - k) / stride) + 1`, then, when padded, the last window
//!   must start inside the input plus left padding: `if pad > 0 && (out - 1) * stride >= in + pad
//!   { out -= 1 }` ([`RoundMode::Floor`] uses `floor` instead of `ceil`); global pooling gives 1x1;
//! - inner product: `num_output x 1 x 1`; concat: channels add up, H and W must agree;
//! - element-wise layers (ReLU, LRN, Dropout, Softmax, BatchNorm, Scale) keep the shape and may
//!   work in place (top == bottom).
//!
//! All arithmetic is checked, and no blob may exceed [`MAX_BLOB_VALUES`] per image, no learned
//! tensor [`MAX_TENSOR_VALUES`], and a network's learned values [`MAX_NET_PARAMS`] in all
//! (`docs/LIMITS.md`), so a definition that passes shape inference is safe to allocate for.
//!
//! It also resolves *taps*: the names a user may ask a descriptor of. A tap is a blob name
//! ("conv1", "fire6/concat", "pool5/7x7_s1"), whose value is taken after the last layer that
//! writes the blob (so in-place ReLUs are included, as `net.blobs[...]` in Caffe), or a layer
//! name ("relu1"), whose value is its first top right after that layer ran.

use std::collections::BTreeMap;

use crate::error::NetError;
use crate::graph::{Layer, LayerKind, NetDef, PoolParams, RoundMode, Shape};
use crate::limits::{MAX_BLOB_VALUES, MAX_NET_PARAMS, MAX_TENSOR_VALUES, product_within};

/// Shapes of every blob of a network, per image.
#[derive(Clone, Debug, PartialEq)]
pub struct BlobShapes {
    /// Network input blobs in declaration order.
    pub inputs: Vec<(String, Shape)>,
    /// Every blob by name. In-place layers never change a shape, so one shape per name.
    pub blobs: BTreeMap<String, Shape>,
    /// For each layer (same index as `NetDef::layers`), the shapes of its tops in order.
    pub layer_outputs: Vec<Vec<Shape>>,
    /// For each layer, the shapes of its bottoms in order (empty for Input layers).
    pub layer_inputs: Vec<Vec<Shape>>,
    /// Blob name -> index of the last layer that writes it.
    last_writer: BTreeMap<String, usize>,
    /// Layer name -> index.
    layer_index: BTreeMap<String, usize>,
    net: String,
}

/// A resolved tap: which blob to read, after which layer, and its shape.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Tap {
    /// The name the user asked for.
    pub name: String,
    /// The blob holding the value.
    pub blob: String,
    /// Index in `NetDef::layers` of the layer after which the blob holds the tapped value; a
    /// forward pass for this tap need not run any later layer.
    pub after_layer: usize,
    /// The tapped blob's shape.
    pub shape: Shape,
}

impl BlobShapes {
    /// Shape of a blob by name.
    pub fn blob(&self, name: &str) -> Option<Shape> {
        self.blobs.get(name).copied()
    }

    /// Output shape (first top) of a layer by name.
    pub fn layer_output(&self, layer: &str) -> Option<Shape> {
        let i = *self.layer_index.get(layer)?;
        self.layer_outputs.get(i)?.first().copied()
    }

    /// The single network input (the first one if there are several).
    pub fn input(&self) -> Option<(&str, Shape)> {
        self.inputs.first().map(|(n, s)| (n.as_str(), *s))
    }

    /// All valid tap names: every blob name, then every layer name that is not also a blob name,
    /// in network order.
    pub fn tap_names(&self) -> Vec<String> {
        let mut by_order: Vec<(usize, &String)> =
            self.last_writer.iter().map(|(b, &i)| (i, b)).collect();
        by_order.sort();
        let mut names: Vec<String> = by_order.into_iter().map(|(_, b)| b.clone()).collect();
        let mut layers: Vec<(usize, &String)> = self
            .layer_index
            .iter()
            .filter(|(l, _)| !self.blobs.contains_key(*l))
            .map(|(l, &i)| (i, l))
            .collect();
        layers.sort();
        names.extend(layers.into_iter().map(|(_, l)| l.clone()));
        names
    }

    /// Resolve a tap name (blob name first, then layer name).
    pub fn resolve_tap(&self, net: &NetDef, name: &str) -> Result<Tap, NetError> {
        if let (Some(&after_layer), Some(&shape)) =
            (self.last_writer.get(name), self.blobs.get(name))
        {
            return Ok(Tap { name: name.to_owned(), blob: name.to_owned(), after_layer, shape });
        }
        if let Some(&i) = self.layer_index.get(name) {
            let top = net.layers.get(i).and_then(|l| l.tops.first());
            let shape = self.layer_outputs.get(i).and_then(|s| s.first());
            if let (Some(top), Some(&shape)) = (top, shape) {
                return Ok(Tap { name: name.to_owned(), blob: top.clone(), after_layer: i, shape });
            }
        }
        Err(NetError::UnknownTap {
            net: self.net.clone(),
            name: name.to_owned(),
            valid: self.tap_names().join(", "),
        })
    }
}

impl NetDef {
    /// Infer the shape of every blob (Caffe semantics, see the module docs).
    pub fn blob_shapes(&self) -> Result<BlobShapes, NetError> {
        let mut out = BlobShapes {
            inputs: Vec::new(),
            blobs: BTreeMap::new(),
            layer_outputs: Vec::with_capacity(self.layers.len()),
            layer_inputs: Vec::with_capacity(self.layers.len()),
            last_writer: BTreeMap::new(),
            layer_index: BTreeMap::new(),
            net: self.name.clone(),
        };
        let mut params = 0usize;
        for (i, layer) in self.layers.iter().enumerate() {
            let err = |problem: String| NetError::Graph {
                net: self.name.clone(),
                layer: layer.name.clone(),
                problem,
            };
            if out.layer_index.insert(layer.name.clone(), i).is_some() {
                return Err(err("duplicate layer name".into()));
            }
            let mut ins = Vec::with_capacity(layer.bottoms.len());
            for b in &layer.bottoms {
                let Some(&s) = out.blobs.get(b) else {
                    return Err(err(format!(
                        "bottom blob '{b}' is not produced by any earlier layer"
                    )));
                };
                ins.push(s);
            }
            let shape = layer_output(layer, &ins).map_err(err)?;
            match shape.checked_len() {
                Some(n) if n <= MAX_BLOB_VALUES => {}
                _ => {
                    return Err(err(format!(
                        "output {shape} holds more than {MAX_BLOB_VALUES} values per image (docs/LIMITS.md)"
                    )));
                }
            }
            params = layer_params(layer, &ins)
                .and_then(|n| params.checked_add(n))
                .filter(|&n| n <= MAX_NET_PARAMS)
                .ok_or_else(|| {
                    err(format!(
                        "learned parameters exceed the limits of {MAX_TENSOR_VALUES} values per tensor and {MAX_NET_PARAMS} per network (docs/LIMITS.md)"
                    ))
                })?;
            if layer.tops.len() != 1 {
                return Err(err(format!("has {} tops, expected exactly 1", layer.tops.len())));
            }
            let Some(top) = layer.tops.first() else {
                return Err(err("has no top".into()));
            };
            if let Some(&prev) = out.blobs.get(top) {
                let in_place = layer.bottoms.len() == 1 && layer.bottoms.first() == Some(top);
                if !in_place || !is_elementwise(&layer.kind) {
                    return Err(err(format!(
                        "top '{top}' overwrites an existing blob; only element-wise layers may work in place"
                    )));
                }
                if prev != shape {
                    return Err(err(format!(
                        "in-place top '{top}' changes shape {prev} -> {shape}"
                    )));
                }
            }
            if let LayerKind::Input(_) = layer.kind {
                out.inputs.push((top.clone(), shape));
            }
            out.blobs.insert(top.clone(), shape);
            out.last_writer.insert(top.clone(), i);
            out.layer_outputs.push(vec![shape]);
            out.layer_inputs.push(ins);
        }
        if out.inputs.is_empty() {
            return Err(NetError::Graph {
                net: self.name.clone(),
                layer: String::new(),
                problem: "the network declares no input".into(),
            });
        }
        Ok(out)
    }

    /// Index of a layer by name.
    pub fn layer_index(&self, name: &str) -> Option<usize> {
        self.layers.iter().position(|l| l.name == name)
    }
}

fn is_elementwise(kind: &LayerKind) -> bool {
    matches!(
        kind,
        LayerKind::ReLU { .. }
            | LayerKind::Dropout
            | LayerKind::BatchNorm { .. }
            | LayerKind::Scale { .. }
            | LayerKind::Softmax
            | LayerKind::Lrn(_)
    )
}

/// Learned values of a layer on inputs `ins` (its largest tensor within [`MAX_TENSOR_VALUES`]),
/// `None` past a limit. The tensors are those of [`crate::weights::param_specs`].
fn layer_params(layer: &Layer, ins: &[Shape]) -> Option<usize> {
    let c_in = ins.first().map_or(0, |s| s.c);
    let tensor = |dims: &[usize]| product_within(dims, MAX_TENSOR_VALUES);
    match &layer.kind {
        LayerKind::Convolution(p) => {
            let w = tensor(&[p.num_output, c_in / p.group.max(1), p.kernel_h, p.kernel_w])?;
            w.checked_add(if p.bias_term { p.num_output } else { 0 })
        }
        LayerKind::InnerProduct(p) => {
            let w = tensor(&[p.num_output, ins.first()?.checked_len()?])?;
            w.checked_add(if p.bias_term { p.num_output } else { 0 })
        }
        LayerKind::BatchNorm { .. } => c_in.checked_mul(2)?.checked_add(1),
        LayerKind::Scale { bias_term } => c_in.checked_mul(if *bias_term { 2 } else { 1 }),
        _ => Some(0),
    }
}

fn one_input(ins: &[Shape]) -> Result<Shape, String> {
    match ins {
        [s] => Ok(*s),
        _ => Err(format!("expects exactly 1 bottom, has {}", ins.len())),
    }
}

/// `input + 2 pad`, checked.
fn padded(input: usize, pad: usize) -> Result<usize, String> {
    pad.checked_mul(2)
        .and_then(|p| p.checked_add(input))
        .ok_or_else(|| format!("input {input} plus padding {pad} on both sides overflows"))
}

/// Caffe's convolution output size along one axis.
pub fn conv_out(input: usize, kernel: usize, stride: usize, pad: usize) -> Result<usize, String> {
    if stride == 0 || kernel == 0 {
        return Err(format!("kernel {kernel} and stride {stride} must be positive"));
    }
    let padded = padded(input, pad)?;
    if padded < kernel {
        return Err(format!("kernel {kernel} larger than padded input {padded}"));
    }
    ((padded - kernel) / stride).checked_add(1).ok_or_else(|| "output size overflows".into())
}

/// Caffe's pooling output size along one axis (ceil rounding plus the padded-window clip, or
/// floor rounding).
pub fn pool_out(
    input: usize,
    kernel: usize,
    stride: usize,
    pad: usize,
    round: RoundMode,
) -> Result<usize, String> {
    if stride == 0 || kernel == 0 {
        return Err(format!("kernel {kernel} and stride {stride} must be positive"));
    }
    if pad >= kernel {
        return Err(format!("pad {pad} must be smaller than kernel {kernel}"));
    }
    let padded = padded(input, pad)?;
    if padded < kernel {
        return Err(format!("kernel {kernel} larger than padded input {padded}"));
    }
    let span = padded - kernel;
    let mut out = match round {
        RoundMode::Ceil => span.div_ceil(stride),
        RoundMode::Floor => span / stride,
    }
    .checked_add(1)
    .ok_or("output size overflows")?;
    // out >= 1 and (out - 1) * stride <= span + stride - 1 < padded + stride: no overflow
    // for values that passed `padded`, but checked all the same.
    let last = (out - 1).checked_mul(stride).ok_or("pooling window offset overflows")?;
    if pad > 0 && last >= input + pad {
        out -= 1;
    }
    Ok(out)
}

/// Effective kernel, stride and pad of a pooling layer on an input (global pooling resolved).
pub fn pool_geometry(p: &PoolParams, input: Shape) -> PoolParams {
    if p.global {
        PoolParams {
            kernel_h: input.h,
            kernel_w: input.w,
            stride_h: 1,
            stride_w: 1,
            pad_h: 0,
            pad_w: 0,
            ..p.clone()
        }
    } else {
        p.clone()
    }
}

fn layer_output(layer: &Layer, ins: &[Shape]) -> Result<Shape, String> {
    match &layer.kind {
        LayerKind::Input(s) => {
            if !ins.is_empty() {
                return Err("an Input layer takes no bottom".into());
            }
            if s.is_empty() {
                return Err(format!("input shape {s} is empty"));
            }
            Ok(*s)
        }
        LayerKind::Convolution(p) => {
            let i = one_input(ins)?;
            if p.group == 0 || i.c % p.group != 0 || p.num_output % p.group != 0 {
                return Err(format!(
                    "group {} must divide input channels {} and num_output {}",
                    p.group, i.c, p.num_output
                ));
            }
            if p.num_output == 0 {
                return Err("num_output must be positive".into());
            }
            let h = conv_out(i.h, p.kernel_h, p.stride_h, p.pad_h)?;
            let w = conv_out(i.w, p.kernel_w, p.stride_w, p.pad_w)?;
            Ok(Shape::new(p.num_output, h, w))
        }
        LayerKind::Pooling(p) => {
            let i = one_input(ins)?;
            let g = pool_geometry(p, i);
            let h = pool_out(i.h, g.kernel_h, g.stride_h, g.pad_h, g.round)?;
            let w = pool_out(i.w, g.kernel_w, g.stride_w, g.pad_w, g.round)?;
            Ok(Shape::new(i.c, h, w))
        }
        LayerKind::InnerProduct(p) => {
            let i = one_input(ins)?;
            if p.num_output == 0 {
                return Err("num_output must be positive".into());
            }
            if i.is_empty() {
                return Err("empty input".into());
            }
            Ok(Shape::new(p.num_output, 1, 1))
        }
        LayerKind::Concat => {
            let Some(first) = ins.first() else {
                return Err("Concat needs at least one bottom".into());
            };
            let mut c = 0usize;
            for (k, s) in ins.iter().enumerate() {
                if s.h != first.h || s.w != first.w {
                    return Err(format!(
                        "bottom {k} is {s}, but bottom 0 is {first}: spatial sizes must agree"
                    ));
                }
                c = c.checked_add(s.c).ok_or("concatenated channels overflow")?;
            }
            Ok(Shape::new(c, first.h, first.w))
        }
        LayerKind::Lrn(p) => {
            if p.local_size == 0 || p.local_size % 2 == 0 {
                return Err(format!("LRN local_size {} must be odd", p.local_size));
            }
            one_input(ins)
        }
        LayerKind::ReLU { .. }
        | LayerKind::Dropout
        | LayerKind::Softmax
        | LayerKind::BatchNorm { .. }
        | LayerKind::Scale { .. } => one_input(ins),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::{ConvParams, InnerProductParams, LrnParams, PoolMethod};

    fn layer(name: &str, kind: LayerKind, bottoms: &[&str], top: &str) -> Layer {
        Layer {
            name: name.into(),
            kind,
            bottoms: bottoms.iter().map(|s| s.to_string()).collect(),
            tops: vec![top.into()],
        }
    }
    fn conv(n: usize, k: usize, s: usize, p: usize, g: usize) -> LayerKind {
        LayerKind::Convolution(ConvParams {
            num_output: n,
            kernel_h: k,
            kernel_w: k,
            stride_h: s,
            stride_w: s,
            pad_h: p,
            pad_w: p,
            group: g,
            bias_term: true,
        })
    }
    fn pool(k: usize, s: usize, p: usize, round: RoundMode) -> LayerKind {
        LayerKind::Pooling(PoolParams {
            method: PoolMethod::Max,
            kernel_h: k,
            kernel_w: k,
            stride_h: s,
            stride_w: s,
            pad_h: p,
            pad_w: p,
            global: false,
            round,
        })
    }

    #[test]
    fn pool_rounding_matches_caffe() {
        // AlexNet pool1: 55 -> 27; SqueezeNet pool1: 113 -> 56 (ceil) vs 56 (floor)
        assert_eq!(pool_out(55, 3, 2, 0, RoundMode::Ceil), Ok(27));
        assert_eq!(pool_out(113, 3, 2, 0, RoundMode::Ceil), Ok(56));
        assert_eq!(pool_out(112, 3, 2, 0, RoundMode::Ceil), Ok(56));
        assert_eq!(pool_out(112, 3, 2, 0, RoundMode::Floor), Ok(55));
        // GoogLeNet pool1/3x3_s2: 112 -> 56 (ceil, no pad)
        assert_eq!(pool_out(112, 3, 2, 0, RoundMode::Ceil), Ok(56));
        // Padded pooling clip: in 4, k 2, s 2, pad 1: ceil(4/2)+1 = 3, (3-1)*2=4 >= 5? no -> 3
        assert_eq!(pool_out(4, 2, 2, 1, RoundMode::Ceil), Ok(3));
        // in 5, k 3, s 2, pad 1: ceil(4/2)+1 = 3; (2)*2=4 >= 6? no -> 3
        assert_eq!(pool_out(5, 3, 2, 1, RoundMode::Ceil), Ok(3));
        // in 6, k 3, s 3, pad 1: ceil(5/3)+1 = 3; 2*3=6 >= 7? no. in 5,k 2,s 3,p 1: ceil(5/3)+1=3; 6>=6 -> 2
        assert_eq!(pool_out(5, 2, 3, 1, RoundMode::Ceil), Ok(2));
        assert!(pool_out(3, 3, 2, 3, RoundMode::Ceil).is_err());
        assert!(pool_out(3, 3, 0, 0, RoundMode::Ceil).is_err());
    }

    #[test]
    fn small_net_shapes_and_taps() {
        let net = NetDef {
            name: "t".into(),
            layers: vec![
                layer("data", LayerKind::Input(Shape::new(3, 227, 227)), &[], "data"),
                layer("conv1", conv(96, 11, 4, 0, 1), &["data"], "conv1"),
                layer("relu1", LayerKind::ReLU { negative_slope: 0.0 }, &["conv1"], "conv1"),
                layer(
                    "norm1",
                    LayerKind::Lrn(LrnParams { local_size: 5, alpha: 1e-4, beta: 0.75, k: 1.0 }),
                    &["conv1"],
                    "norm1",
                ),
                layer("pool1", pool(3, 2, 0, RoundMode::Ceil), &["norm1"], "pool1"),
                layer("conv2", conv(256, 5, 1, 2, 2), &["pool1"], "conv2"),
                layer("a", conv(10, 1, 1, 0, 1), &["conv2"], "a"),
                layer("b", conv(20, 3, 1, 1, 1), &["conv2"], "b"),
                layer("cat", LayerKind::Concat, &["a", "b"], "cat/out"),
                layer(
                    "fc",
                    LayerKind::InnerProduct(InnerProductParams { num_output: 7, bias_term: true }),
                    &["cat/out"],
                    "fc",
                ),
            ],
        };
        let s = net.blob_shapes().expect("shapes");
        assert_eq!(s.blob("conv1"), Some(Shape::new(96, 55, 55)));
        assert_eq!(s.blob("pool1"), Some(Shape::new(96, 27, 27)));
        assert_eq!(s.blob("conv2"), Some(Shape::new(256, 27, 27)));
        assert_eq!(s.blob("cat/out"), Some(Shape::new(30, 27, 27)));
        assert_eq!(s.blob("fc"), Some(Shape::new(7, 1, 1)));
        let t = s.resolve_tap(&net, "conv1").expect("tap");
        assert_eq!((t.blob.as_str(), t.after_layer), ("conv1", 2));
        let t = s.resolve_tap(&net, "cat").expect("tap");
        assert_eq!((t.blob.as_str(), t.after_layer), ("cat/out", 8));
        let t = s.resolve_tap(&net, "relu1").expect("tap");
        assert_eq!((t.blob.as_str(), t.after_layer), ("conv1", 2));
        let e = s.resolve_tap(&net, "nope").expect_err("unknown tap");
        let msg = e.to_string();
        assert!(msg.contains("nope") && msg.contains("pool1") && msg.contains("relu1"), "{msg}");
        assert_eq!(s.tap_names().first().map(String::as_str), Some("data"));
    }

    #[test]
    fn graph_errors() {
        let base = vec![layer("data", LayerKind::Input(Shape::new(3, 8, 8)), &[], "data")];
        let mut n = NetDef { name: "t".into(), layers: base.clone() };
        n.layers.push(layer("c", conv(4, 3, 1, 0, 1), &["missing"], "c"));
        assert!(n.blob_shapes().expect_err("bottom").to_string().contains("missing"));

        let mut n = NetDef { name: "t".into(), layers: base.clone() };
        n.layers.push(layer("c", conv(4, 3, 1, 0, 2), &["data"], "c"));
        assert!(n.blob_shapes().expect_err("group").to_string().contains("group"));

        let mut n = NetDef { name: "t".into(), layers: base.clone() };
        n.layers.push(layer("c", conv(4, 3, 1, 0, 1), &["data"], "data"));
        assert!(n.blob_shapes().expect_err("inplace").to_string().contains("in place"));

        let mut n = NetDef { name: "t".into(), layers: base.clone() };
        n.layers.push(layer("c", conv(4, 9, 1, 0, 1), &["data"], "c"));
        assert!(n.blob_shapes().expect_err("kernel").to_string().contains("larger"));

        let mut n = NetDef { name: "t".into(), layers: base };
        n.layers.push(layer("p", pool(2, 2, 0, RoundMode::Ceil), &["data"], "p"));
        n.layers.push(layer("k", LayerKind::Concat, &["data", "p"], "k"));
        assert!(n.blob_shapes().expect_err("concat").to_string().contains("spatial"));
    }
}
