//! The forward plan of one tap set: which kernels run in which order on which buffer views.
//! Pure host logic (no GPU): the layer graph becomes a list of [`Op`]s over *roots* (activation
//! buffers, per image `stride` floats), with
//!
//! - in-place ReLU / BatchNorm / Scale / Dropout right after a convolution or inner product fused
//!   into its epilogue (per-channel scale and shift, then leaky ReLU);
//! - every Concat output one root, its bottoms written straight into their channel slice where
//!   the producing layer can write a view (convolution, inner product, pooling, LRN), else copied;
//! - only layers up to the deepest tap; each tap captured right after the layer it names;
//! - roots sharing physical buffers when their lifetimes do not overlap.

use std::collections::{BTreeMap, BTreeSet};

use dejavu_engine::EngineError;
use dejavu_net::{BlobShapes, LayerKind, LrnParams, Model, PoolMethod, Shape, Tensor};

/// A blob's place: channels `[off / (h*w), ...)` of root `root`, per image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct View {
    pub root: usize,
    /// Offset of the first value within one image of the root, in floats.
    pub off: usize,
    pub shape: Shape,
}

/// Geometry of a convolution or an inner product (a convolution whose kernel is its input).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct ConvGeom {
    pub input: Shape,
    pub output: Shape,
    pub group: usize,
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    pub ph: usize,
    pub pw: usize,
}

impl ConvGeom {
    /// Reduction length of one output value.
    pub fn k(&self) -> usize {
        self.input.c / self.group * self.kh * self.kw
    }
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Op {
    /// `layer` names the weights; `post` is (scale, shift) per output channel.
    Conv {
        layer: String,
        geom: ConvGeom,
        src: View,
        dst: View,
        post: Vec<[f32; 2]>,
        relu: Option<f32>,
    },
    Pool {
        src: View,
        dst: View,
        max: bool,
        kh: usize,
        kw: usize,
        sh: usize,
        sw: usize,
        ph: usize,
        pw: usize,
    },
    Lrn {
        src: View,
        dst: View,
        p: LrnParams,
    },
    /// In place: `x * scale[c] + shift[c]`, then leaky ReLU.
    Eltwise {
        view: View,
        post: Vec<[f32; 2]>,
        relu: Option<f32>,
    },
    /// In place, across channels.
    Softmax {
        view: View,
    },
    Copy {
        src: View,
        dst: View,
    },
}

impl Op {
    fn reads(&self) -> Vec<usize> {
        match self {
            Op::Conv { src, .. }
            | Op::Pool { src, .. }
            | Op::Lrn { src, .. }
            | Op::Copy { src, .. } => vec![src.root],
            Op::Eltwise { view, .. } | Op::Softmax { view } => vec![view.root],
        }
    }
    fn writes(&self) -> Vec<usize> {
        match self {
            Op::Conv { dst, .. }
            | Op::Pool { dst, .. }
            | Op::Lrn { dst, .. }
            | Op::Copy { dst, .. } => vec![dst.root],
            Op::Eltwise { view, .. } | Op::Softmax { view } => vec![view.root],
        }
    }
}

/// One op and the layer it comes from (for labels and per-layer timings).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Step {
    pub layer: String,
    pub op: Op,
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Plan {
    /// Floats per image of each root.
    pub roots: Vec<usize>,
    /// Physical buffer of each root, and the per-image size of each physical buffer.
    pub phys_of_root: Vec<usize>,
    pub phys: Vec<usize>,
    pub steps: Vec<Step>,
    pub input: View,
    /// Compact views (offset 0, stride = length) holding each tap's value at the end.
    pub taps: Vec<View>,
}

/// Per-channel (scale, shift) of an in-place BatchNorm or Scale layer.
pub(crate) fn affine_of(model: &Model, layer: usize) -> Result<Vec<[f32; 2]>, EngineError> {
    let l =
        model.net.layers.get(layer).ok_or_else(|| invalid(model, format!("no layer {layer}")))?;
    let blobs = model.weights.layer(&l.name).unwrap_or(&[]);
    let get = |i: usize| -> Result<&Tensor, EngineError> {
        blobs.get(i).ok_or_else(|| {
            invalid(
                model,
                format!("layer '{}' ({}) lacks weight blob {i}", l.name, l.kind.type_name()),
            )
        })
    };
    match &l.kind {
        LayerKind::BatchNorm { eps } => {
            let (mean, var) = (get(0)?, get(1)?);
            let factor = match blobs.get(2).and_then(|t| t.data.first()) {
                Some(&f) if f != 0.0 => 1.0 / f as f64,
                Some(_) => 0.0,
                None => 1.0,
            };
            if mean.data.len() != var.data.len() {
                return Err(invalid(
                    model,
                    format!(
                        "layer '{}': mean has {} values, variance {}",
                        l.name,
                        mean.data.len(),
                        var.data.len()
                    ),
                ));
            }
            Ok(mean
                .data
                .iter()
                .zip(&var.data)
                .map(|(&m, &v)| {
                    let a = 1.0 / (v as f64 * factor + *eps as f64).sqrt();
                    [a as f32, (-(m as f64) * factor * a) as f32]
                })
                .collect())
        }
        LayerKind::Scale { bias_term } => {
            let gamma = get(0)?;
            let beta = if *bias_term { Some(get(1)?) } else { None };
            Ok(gamma
                .data
                .iter()
                .enumerate()
                .map(|(i, &g)| [g, beta.and_then(|b| b.data.get(i).copied()).unwrap_or(0.0)])
                .collect())
        }
        other => Err(invalid(
            model,
            format!("layer '{}' ({}) is not an affine layer", l.name, other.type_name()),
        )),
    }
}

pub(crate) fn invalid(model: &Model, message: String) -> EngineError {
    EngineError::Invalid { model: model.name.clone(), message }
}

/// Resolves `taps` against the model, returning (blob, after_layer, shape) per tap.
pub(crate) fn resolve_taps(
    model: &Model,
    shapes: &BlobShapes,
    taps: &[&str],
) -> Result<Vec<dejavu_net::Tap>, EngineError> {
    taps.iter()
        .map(|t| {
            shapes.resolve_tap(&model.net, t).map_err(|_| EngineError::UnknownTap {
                model: model.name.clone(),
                name: (*t).to_owned(),
                valid: shapes.tap_names().join(", "),
            })
        })
        .collect()
}

/// Builds the plan computing `taps`.
pub(crate) fn build(
    model: &Model,
    shapes: &BlobShapes,
    taps: &[dejavu_net::Tap],
) -> Result<Plan, EngineError> {
    let net = &model.net;
    let Some(stop) = taps.iter().map(|t| t.after_layer).max() else {
        return Err(invalid(model, "no tap requested".into()));
    };
    let mut roots: Vec<usize> = Vec::new();
    let new_root = |roots: &mut Vec<usize>, len: usize| {
        roots.push(len);
        roots.len() - 1
    };

    // Concat outputs first: which bottoms can be written straight into their slice.
    let mut placement: BTreeMap<String, View> = BTreeMap::new();
    let mut claimed: BTreeSet<String> = BTreeSet::new();
    let producer =
        |blob: &str| net.layers.iter().take(stop + 1).find(|l| l.tops.iter().any(|t| t == blob));
    for (i, l) in net.layers.iter().enumerate().take(stop + 1) {
        if !matches!(l.kind, LayerKind::Concat) {
            continue;
        }
        let out = shape_at(model, shapes, i, true)?;
        let root = new_root(&mut roots, out.len());
        let Some(top) = l.tops.first() else { continue };
        placement.insert(top.clone(), View { root, off: 0, shape: out });
        let mut off = 0;
        for (k, b) in l.bottoms.iter().enumerate() {
            let s =
                shapes.layer_inputs.get(i).and_then(|v| v.get(k)).copied().ok_or_else(|| {
                    invalid(model, format!("layer '{}': no shape for bottom '{b}'", l.name))
                })?;
            let writer_ok = producer(b).is_some_and(|p| {
                matches!(
                    p.kind,
                    LayerKind::Convolution(_)
                        | LayerKind::InnerProduct(_)
                        | LayerKind::Pooling(_)
                        | LayerKind::Lrn(_)
                ) && p.bottoms.first() != Some(b)
            });
            if writer_ok && claimed.insert(b.clone()) && !placement.contains_key(b) {
                placement.insert(b.clone(), View { root, off, shape: s });
            }
            off += s.len();
        }
    }

    let mut steps: Vec<Step> = Vec::new();
    let mut blob_view: BTreeMap<String, View> = BTreeMap::new();
    let mut input: Option<View> = None;
    let mut tap_views: Vec<Option<View>> = vec![None; taps.len()];
    let mut fused_until: Option<usize> = None;
    let last_writer_in_plan = |blob: &str| {
        net.layers.iter().take(stop + 1).rposition(|l| l.tops.iter().any(|t| t == blob))
    };
    // Taps captured by a copy are pinned roots; direct ones pin their own root.
    let mut pinned: BTreeSet<usize> = BTreeSet::new();

    for (i, l) in net.layers.iter().enumerate().take(stop + 1) {
        let skip = fused_until.is_some_and(|f| i <= f);
        if !skip {
            let top = l
                .tops
                .first()
                .ok_or_else(|| invalid(model, format!("layer '{}' has no top", l.name)))?;
            let out = shape_at(model, shapes, i, false)?;
            let bottom = |k: usize| -> Result<View, EngineError> {
                let b = l.bottoms.get(k).ok_or_else(|| {
                    invalid(model, format!("layer '{}' lacks bottom {k}", l.name))
                })?;
                blob_view.get(b).copied().ok_or_else(|| {
                    invalid(model, format!("layer '{}': bottom '{b}' not computed", l.name))
                })
            };
            let in_place = l.bottoms.first() == Some(top);
            let dest = |roots: &mut Vec<usize>| -> View {
                placement.get(top).copied().unwrap_or_else(|| View {
                    root: new_root(roots, out.len()),
                    off: 0,
                    shape: out,
                })
            };
            let step = |op: Op| Step { layer: l.name.clone(), op };
            match &l.kind {
                LayerKind::Input(_) => {
                    if input.is_some() {
                        return Err(invalid(
                            model,
                            format!(
                                "layer '{}': networks with several inputs are not supported by the wgpu backend",
                                l.name
                            ),
                        ));
                    }
                    let v = View { root: new_root(&mut roots, out.len()), off: 0, shape: out };
                    input = Some(v);
                    blob_view.insert(top.clone(), v);
                }
                LayerKind::Convolution(_) | LayerKind::InnerProduct(_) => {
                    let src = bottom(0)?;
                    let (geom, bias) = conv_geom(model, i, src.shape, out)?;
                    let mut post: Vec<[f32; 2]> = bias.iter().map(|&b| [1.0, b]).collect();
                    let mut relu = None;
                    // Fuse the in-place element-wise layers that follow directly.
                    let mut j = i + 1;
                    while j <= stop {
                        let Some(n) = net.layers.get(j) else { break };
                        let inplace_on_top = n.bottoms.len() == 1
                            && n.bottoms.first() == Some(top)
                            && n.tops.first() == Some(top);
                        let tapped_between = taps
                            .iter()
                            .any(|t| t.blob == *top && t.after_layer >= i && t.after_layer < j);
                        if !inplace_on_top || tapped_between {
                            break;
                        }
                        match &n.kind {
                            LayerKind::Dropout => {}
                            LayerKind::ReLU { negative_slope } if relu.is_none() => {
                                relu = Some(*negative_slope)
                            }
                            LayerKind::BatchNorm { .. } | LayerKind::Scale { .. }
                                if relu.is_none() =>
                            {
                                let a = affine_of(model, j)?;
                                if a.len() != post.len() {
                                    return Err(invalid(
                                        model,
                                        format!(
                                            "layer '{}' has {} channels, its input {}",
                                            n.name,
                                            a.len(),
                                            post.len()
                                        ),
                                    ));
                                }
                                for (p, [s, t]) in post.iter_mut().zip(a) {
                                    *p = [p[0] * s, p[1] * s + t];
                                }
                            }
                            _ => break,
                        }
                        fused_until = Some(j);
                        j += 1;
                    }
                    let dst = dest(&mut roots);
                    steps.push(step(Op::Conv {
                        layer: l.name.clone(),
                        geom,
                        src,
                        dst,
                        post,
                        relu,
                    }));
                    blob_view.insert(top.clone(), dst);
                }
                LayerKind::Pooling(p) => {
                    let src = bottom(0)?;
                    let g = dejavu_net::shapes::pool_geometry(p, src.shape);
                    let dst = dest(&mut roots);
                    steps.push(step(Op::Pool {
                        src,
                        dst,
                        max: g.method == PoolMethod::Max,
                        kh: g.kernel_h,
                        kw: g.kernel_w,
                        sh: g.stride_h,
                        sw: g.stride_w,
                        ph: g.pad_h,
                        pw: g.pad_w,
                    }));
                    blob_view.insert(top.clone(), dst);
                }
                LayerKind::Lrn(p) => {
                    let src = bottom(0)?;
                    let dst = if in_place {
                        View { root: new_root(&mut roots, out.len()), off: 0, shape: out }
                    } else {
                        dest(&mut roots)
                    };
                    steps.push(step(Op::Lrn { src, dst, p: p.clone() }));
                    blob_view.insert(top.clone(), dst);
                }
                LayerKind::Concat => {
                    let dst = placement
                        .get(top)
                        .copied()
                        .ok_or_else(|| invalid(model, format!("concat '{}' not placed", l.name)))?;
                    let mut off = 0;
                    for k in 0..l.bottoms.len() {
                        let src = bottom(k)?;
                        let slice = View { root: dst.root, off, shape: src.shape };
                        if src != slice {
                            steps.push(step(Op::Copy { src, dst: slice }));
                        }
                        off += src.shape.len();
                    }
                    blob_view.insert(top.clone(), dst);
                }
                LayerKind::ReLU { .. }
                | LayerKind::BatchNorm { .. }
                | LayerKind::Scale { .. }
                | LayerKind::Dropout
                | LayerKind::Softmax => {
                    let src = bottom(0)?;
                    let view = if in_place {
                        src
                    } else {
                        let dst = dest(&mut roots);
                        steps.push(step(Op::Copy { src, dst }));
                        dst
                    };
                    match &l.kind {
                        LayerKind::ReLU { negative_slope } => steps.push(step(Op::Eltwise {
                            view,
                            post: vec![[1.0, 0.0]; out.c],
                            relu: Some(*negative_slope),
                        })),
                        LayerKind::BatchNorm { .. } | LayerKind::Scale { .. } => {
                            let post = affine_of(model, i)?;
                            if post.len() != out.c {
                                return Err(invalid(
                                    model,
                                    format!(
                                        "layer '{}' has {} channels, its input {}",
                                        l.name,
                                        post.len(),
                                        out.c
                                    ),
                                ));
                            }
                            steps.push(step(Op::Eltwise { view, post, relu: None }));
                        }
                        LayerKind::Softmax => steps.push(step(Op::Softmax { view })),
                        _ => {}
                    }
                    blob_view.insert(top.clone(), view);
                }
            }
        }
        // Capture the taps taken after this layer.
        for (t, tap) in taps.iter().enumerate() {
            if tap.after_layer != i {
                continue;
            }
            let v = blob_view.get(&tap.blob).copied().ok_or_else(|| {
                invalid(model, format!("tap '{}': blob '{}' not computed", tap.name, tap.blob))
            })?;
            let compact = v.off == 0 && roots.get(v.root) == Some(&v.shape.len());
            if compact && last_writer_in_plan(&tap.blob) == Some(i) {
                pinned.insert(v.root);
                tap_views[t] = Some(v);
            } else {
                let dst =
                    View { root: new_root(&mut roots, v.shape.len()), off: 0, shape: v.shape };
                steps.push(Step {
                    layer: format!("tap {}", tap.name),
                    op: Op::Copy { src: v, dst },
                });
                pinned.insert(dst.root);
                tap_views[t] = Some(dst);
            }
        }
    }
    let input = input.ok_or_else(|| {
        invalid(model, "the network declares no Input layer before the taps".into())
    })?;
    let taps: Vec<View> = tap_views
        .into_iter()
        .zip(taps)
        .map(|(v, t)| v.ok_or_else(|| invalid(model, format!("tap '{}' never captured", t.name))))
        .collect::<Result<_, _>>()?;
    let (phys_of_root, phys) = assign_buffers(&roots, &steps, input.root, &pinned);
    Ok(Plan { roots, phys_of_root, phys, steps, input, taps })
}

/// Shape of layer `i`'s top (`concat` picks the layer's output even for Concat).
fn shape_at(
    model: &Model,
    shapes: &BlobShapes,
    i: usize,
    _concat: bool,
) -> Result<Shape, EngineError> {
    shapes
        .layer_outputs
        .get(i)
        .and_then(|v| v.first())
        .copied()
        .ok_or_else(|| invalid(model, format!("no shape for layer {i}")))
}

/// Geometry and bias of convolution / inner-product layer `i`.
pub(crate) fn conv_geom(
    model: &Model,
    i: usize,
    input: Shape,
    output: Shape,
) -> Result<(ConvGeom, Vec<f32>), EngineError> {
    let l = model.net.layers.get(i).ok_or_else(|| invalid(model, format!("no layer {i}")))?;
    let (geom, bias_term) = match &l.kind {
        LayerKind::Convolution(p) => (
            ConvGeom {
                input,
                output,
                group: p.group,
                kh: p.kernel_h,
                kw: p.kernel_w,
                sh: p.stride_h,
                sw: p.stride_w,
                ph: p.pad_h,
                pw: p.pad_w,
            },
            p.bias_term,
        ),
        LayerKind::InnerProduct(p) => (
            ConvGeom {
                input,
                output,
                group: 1,
                kh: input.h,
                kw: input.w,
                sh: 1,
                sw: 1,
                ph: 0,
                pw: 0,
            },
            p.bias_term,
        ),
        other => {
            return Err(invalid(
                model,
                format!("layer '{}' ({}) is not a convolution", l.name, other.type_name()),
            ));
        }
    };
    let bias = if bias_term {
        let b = model.weights.layer(&l.name).and_then(|w| w.get(1)).ok_or_else(|| {
            invalid(model, format!("layer '{}' has bias_term but no bias blob", l.name))
        })?;
        if b.data.len() != output.c {
            return Err(invalid(
                model,
                format!(
                    "layer '{}': bias has {} values, expected {}",
                    l.name,
                    b.data.len(),
                    output.c
                ),
            ));
        }
        b.data.clone()
    } else {
        vec![0.0; output.c]
    };
    Ok((geom, bias))
}

/// Greedy lifetime-based sharing of physical buffers: a root whose first use comes after
/// another's last use may take its buffer. The input and pinned (tap) roots are never shared.
fn assign_buffers(
    roots: &[usize],
    steps: &[Step],
    input: usize,
    pinned: &BTreeSet<usize>,
) -> (Vec<usize>, Vec<usize>) {
    let n = roots.len();
    let mut first = vec![usize::MAX; n];
    let mut last = vec![0usize; n];
    for (s, step) in steps.iter().enumerate() {
        for r in step.op.reads().into_iter().chain(step.op.writes()) {
            if let (Some(f), Some(l)) = (first.get_mut(r), last.get_mut(r)) {
                *f = (*f).min(s);
                *l = (*l).max(s);
            }
        }
    }
    for r in pinned.iter().copied().chain([input]) {
        if let (Some(f), Some(l)) = (first.get_mut(r), last.get_mut(r)) {
            *f = 0;
            *l = usize::MAX;
        }
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by_key(|&r| (first.get(r).copied().unwrap_or(0), r));
    let mut phys: Vec<usize> = Vec::new();
    let mut busy_until: Vec<usize> = Vec::new();
    let mut phys_of_root = vec![0usize; n];
    for r in order {
        let (f, l, len) = (first[r], last[r], roots[r]);
        if f == usize::MAX {
            // Never touched (cannot happen for a valid plan): give it its own buffer.
            phys.push(len);
            busy_until.push(usize::MAX);
            phys_of_root[r] = phys.len() - 1;
            continue;
        }
        let free = |p: usize| busy_until[p] < f;
        let fit = (0..phys.len()).filter(|&p| free(p) && phys[p] >= len).min_by_key(|&p| phys[p]);
        let pick = fit.or_else(|| (0..phys.len()).filter(|&p| free(p)).max_by_key(|&p| phys[p]));
        let p = match pick {
            Some(p) => {
                phys[p] = phys[p].max(len);
                p
            }
            None => {
                phys.push(len);
                busy_until.push(0);
                phys.len() - 1
            }
        };
        busy_until[p] = l;
        phys_of_root[r] = p;
    }
    (phys_of_root, phys)
}

#[cfg(test)]
mod tests {
    use super::*;
    use dejavu_net::{ConvParams, Layer, NetDef, Preprocess, ResizeMode, Weights, WeightsOrigin};

    fn layer(name: &str, kind: LayerKind, bottoms: &[&str], top: &str) -> Layer {
        Layer {
            name: name.into(),
            kind,
            bottoms: bottoms.iter().map(|s| s.to_string()).collect(),
            tops: vec![top.into()],
        }
    }

    fn conv(n: usize, k: usize) -> LayerKind {
        LayerKind::Convolution(ConvParams {
            num_output: n,
            kernel_h: k,
            kernel_w: k,
            stride_h: 1,
            stride_w: 1,
            pad_h: k / 2,
            pad_w: k / 2,
            group: 1,
            bias_term: false,
        })
    }

    fn model(layers: Vec<Layer>) -> (Model, BlobShapes) {
        let net = NetDef { name: "t".into(), layers };
        let shapes = net.blob_shapes().expect("valid net");
        // Planning reads only biases and batch-norm / scale blobs; these nets have none.
        let weights = Weights::default();
        let m = Model {
            name: "t".into(),
            net,
            weights,
            weights_origin: WeightsOrigin::SeededRandom(1),
            preprocess: Preprocess {
                input_w: 8,
                input_h: 8,
                mean_bgr: [0.0; 3],
                scale: 1.0,
                resize: ResizeMode::Whole,
            },
            labels: None,
            source: "test".into(),
        };
        (m, shapes)
    }

    fn plan_for(m: &Model, s: &BlobShapes, taps: &[&str]) -> Plan {
        let t = resolve_taps(m, s, taps).expect("taps resolve");
        build(m, s, &t).expect("plan builds")
    }

    fn fire() -> Vec<Layer> {
        vec![
            layer("data", LayerKind::Input(Shape::new(3, 8, 8)), &[], "data"),
            layer("sq", conv(4, 1), &["data"], "sq"),
            layer("sq_relu", LayerKind::ReLU { negative_slope: 0.0 }, &["sq"], "sq"),
            layer("e1", conv(5, 1), &["sq"], "e1"),
            layer("e1_relu", LayerKind::ReLU { negative_slope: 0.0 }, &["e1"], "e1"),
            layer("e3", conv(6, 3), &["sq"], "e3"),
            layer("cat", LayerKind::Concat, &["e1", "e3", "data"], "cat"),
            layer("next", conv(2, 1), &["cat"], "next"),
            layer("next2", conv(2, 1), &["next"], "next2"),
            layer("next3", conv(2, 1), &["next2"], "next3"),
        ]
    }

    #[test]
    fn relu_fuses_and_convolutions_write_into_the_concat() {
        let (m, s) = model(fire());
        let p = plan_for(&m, &s, &["cat"]);
        let kinds: Vec<&str> = p
            .steps
            .iter()
            .map(|st| match &st.op {
                Op::Conv { relu: Some(_), .. } => "conv+relu",
                Op::Conv { .. } => "conv",
                Op::Copy { .. } => "copy",
                _ => "other",
            })
            .collect();
        // sq+relu, e1+relu, e3 written in place; only the input blob is copied into the concat.
        assert_eq!(kinds, ["conv+relu", "conv+relu", "conv", "copy"]);
        let cat = p.taps[0];
        for st in &p.steps[1..] {
            let dst = match &st.op {
                Op::Conv { dst, .. } | Op::Copy { dst, .. } => *dst,
                other => panic!("unexpected {other:?}"),
            };
            assert_eq!(dst.root, cat.root, "{} writes into the concat root", st.layer);
        }
        let offs: Vec<usize> = p.steps[1..]
            .iter()
            .map(|st| match &st.op {
                Op::Conv { dst, .. } | Op::Copy { dst, .. } => dst.off,
                _ => 0,
            })
            .collect();
        assert_eq!(offs, [0, 5 * 64, 11 * 64]);
    }

    #[test]
    fn plan_stops_at_the_deepest_tap_and_shares_dead_buffers() {
        let (m, s) = model(fire());
        let short = plan_for(&m, &s, &["e1"]);
        assert!(
            short.steps.iter().all(|st| st.layer != "e3" && st.layer != "next"),
            "nothing past the tap runs"
        );
        let long = plan_for(&m, &s, &["next3"]);
        // next and next3 are alive at disjoint times: they may share one buffer.
        assert!(
            long.phys.len() < long.roots.len(),
            "some roots share buffers: {:?}",
            long.phys_of_root
        );
        // A root is never shared with one alive at the same step.
        for st in &long.steps {
            let (r, w) = (st.op.reads(), st.op.writes());
            for a in &r {
                for b in &w {
                    if a != b {
                        assert_ne!(
                            long.phys_of_root[*a], long.phys_of_root[*b],
                            "step {} reads and writes one buffer",
                            st.layer
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn a_layer_tap_before_an_in_place_relu_blocks_fusion() {
        let (m, s) = model(fire());
        // The blob "sq" is the value after its in-place ReLU; the conv layer's own name (here
        // different from its top) is the value before it.
        let mut layers = fire();
        layers[1].name = "sq_conv".into();
        let (m2, s2) = model(layers);
        let p = plan_for(&m2, &s2, &["sq_conv", "sq"]);
        assert!(
            matches!(p.steps.first().map(|s| &s.op), Some(Op::Conv { relu: None, .. })),
            "no fusion across a tap"
        );
        assert!(p.steps.iter().any(|s| matches!(s.op, Op::Eltwise { .. })), "ReLU runs on its own");
        let fused = plan_for(&m, &s, &["sq"]);
        assert!(matches!(fused.steps.first().map(|s| &s.op), Some(Op::Conv { relu: Some(_), .. })));
    }
}
