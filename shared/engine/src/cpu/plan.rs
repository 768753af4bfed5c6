//! Planning: a network's layers become fused steps over shared buffers (see the
//! [module docs](super)): one view per blob, BatchNorm/Scale/ReLU folded into the layer before,
//! Concat inputs written in place, and buffers shared by blobs whose lifetimes do not overlap.

use std::collections::HashMap;

use dejavu_net::{BlobShapes, Layer, LayerKind, Model, Shape, Tensor};

use super::conv::ConvKernel;
use super::lrn::LrnKernel;
use super::ops::FcKernel;
use super::pool::PoolKernel;
use crate::EngineError;

/// Where a blob lives: `shape.len()` values per image starting at `off` within each image's
/// `img_len` slice of buffer `buf`.
#[derive(Clone, Copy, Debug)]
pub(super) struct BlobView {
    pub(super) buf: usize,
    pub(super) off: usize,
    pub(super) shape: Shape,
}

/// What a step computes.
#[derive(Debug)]
pub(super) enum Op {
    Conv(ConvKernel),
    Fc(FcKernel),
    Pool(PoolKernel),
    Lrn(LrnKernel),
    Relu(f32),
    Affine { scale: Vec<f32>, shift: Vec<f32> },
    Softmax,
    Concat,
}

/// One planned step: an op (possibly with fused layers) from source blobs to a destination blob.
#[derive(Debug)]
pub(super) struct Step {
    /// Net layer indices computed by this step, in order.
    pub(super) layers: Vec<usize>,
    pub(super) op: Op,
    pub(super) srcs: Vec<usize>,
    pub(super) dst: usize,
}

impl Step {
    /// Convolution and inner-product FLOPs (2 per multiply-add) per image.
    pub(super) fn flops(&self) -> u64 {
        match &self.op {
            Op::Conv(k) => k.flops(),
            Op::Fc(k) => k.flops(),
            _ => 0,
        }
    }
}

/// A network planned for the CPU backend: the steps, the blob views and the buffers they need.
pub(super) struct Plan {
    pub(super) blobs: Vec<BlobView>,
    /// Blob name -> blob id, as of the end of the network.
    pub(super) blob_ids: HashMap<String, usize>,
    pub(super) steps: Vec<Step>,
    /// Per net layer: how many steps must run for its output to be complete.
    pub(super) run_until: Vec<usize>,
    /// Per net layer: whether the state right after it exists (false when fused with a later
    /// layer that writes the same blob).
    pub(super) observable: Vec<bool>,
    /// Floats per image of each buffer.
    pub(super) buf_len: Vec<usize>,
    /// The input blob.
    pub(super) input: usize,
}

impl Plan {
    /// Plans `model`, whose blob shapes are `shapes`.
    pub(super) fn new(model: &Model, shapes: &BlobShapes) -> Result<Self, EngineError> {
        let mut p = Planner {
            model,
            shapes,
            blobs: Vec::new(),
            ids: HashMap::new(),
            steps: Vec::new(),
            layer_step: Vec::new(),
            input: None,
        };
        for (i, layer) in model.net.layers.iter().enumerate() {
            p.layer(i, layer)?;
        }
        let Some(input) = p.input else {
            return Err(invalid(model, "the network declares no input".into()));
        };
        let Planner { mut blobs, ids, mut steps, layer_step, .. } = p;
        alias_concats(&mut blobs, &mut steps, input);
        validate_aliasing(model, &blobs, &steps)?;
        assign_slots(&mut blobs, &steps, input);

        let mut run_until = Vec::with_capacity(layer_step.len());
        let mut observable = Vec::with_capacity(layer_step.len());
        let mut acc = 0;
        for (i, s) in layer_step.iter().enumerate() {
            if let Some(s) = *s {
                acc = acc.max(s + 1);
            }
            run_until.push(acc);
            let obs = match s {
                Some(s) => steps.get(*s).and_then(|st| st.layers.last()) == Some(&i),
                None => true,
            };
            observable.push(obs);
        }
        let nbuf = blobs.iter().map(|b| b.buf + 1).max().unwrap_or(0);
        let mut buf_len = vec![0usize; nbuf];
        for b in &blobs {
            if let Some(l) = buf_len.get_mut(b.buf) {
                *l = (*l).max(b.off + b.shape.len());
            }
        }
        Ok(Self { blobs, blob_ids: ids, steps, run_until, observable, buf_len, input })
    }

    /// Scratch floats one thread needs to run any step of the plan.
    pub(super) fn scratch_len(&self, threads: usize) -> usize {
        self.steps
            .iter()
            .map(|s| match &s.op {
                Op::Conv(k) => k.scratch_len(threads),
                Op::Lrn(k) => k.scratch_len(),
                _ => 0,
            })
            .max()
            .unwrap_or(0)
    }
}

pub(super) fn invalid(model: &Model, message: String) -> EngineError {
    EngineError::Invalid { model: model.name.clone(), message }
}

pub(super) fn invalid_name(model: &str, message: String) -> EngineError {
    EngineError::Invalid { model: model.to_owned(), message }
}

struct Planner<'a> {
    model: &'a Model,
    shapes: &'a BlobShapes,
    blobs: Vec<BlobView>,
    ids: HashMap<String, usize>,
    steps: Vec<Step>,
    layer_step: Vec<Option<usize>>,
    input: Option<usize>,
}

impl Planner<'_> {
    fn new_blob(&mut self, name: &str, shape: Shape) -> usize {
        let id = self.blobs.len();
        self.blobs.push(BlobView { buf: id, off: 0, shape });
        self.ids.insert(name.to_owned(), id);
        id
    }

    fn err(&self, layer: &Layer, problem: String) -> EngineError {
        invalid(
            self.model,
            format!("layer '{}' ({}): {problem}", layer.name, layer.kind.type_name()),
        )
    }

    fn weights(&self, layer: &Layer) -> Result<&[Tensor], EngineError> {
        self.model
            .weights
            .layer(&layer.name)
            .ok_or_else(|| self.err(layer, "has no weights".into()))
    }

    fn tensor<'t>(
        &self,
        layer: &Layer,
        blobs: &'t [Tensor],
        i: usize,
        len: usize,
        what: &str,
    ) -> Result<&'t [f32], EngineError> {
        let Some(t) = blobs.get(i) else {
            return Err(self.err(layer, format!("weight blob {i} ({what}) is missing")));
        };
        if t.data.len() != len {
            return Err(self.err(
                layer,
                format!(
                    "weight blob {i} ({what}) has {} values (shape {:?}), expected {len}",
                    t.data.len(),
                    t.shape
                ),
            ));
        }
        Ok(&t.data)
    }

    fn push(&mut self, i: usize, op: Op, srcs: Vec<usize>, dst: usize) {
        self.layer_step.push(Some(self.steps.len()));
        self.steps.push(Step { layers: vec![i], op, srcs, dst });
    }

    /// Fuses layer `i` into the last step when that step wrote `blob` and can absorb it.
    fn try_fuse(
        &mut self,
        i: usize,
        blob: usize,
        kind: &LayerKind,
        affine: Option<(&[f32], &[f32])>,
    ) -> bool {
        let n = self.steps.len();
        let Some(last) = self.steps.last_mut() else { return false };
        if last.dst != blob {
            return false;
        }
        let fused = match (&mut last.op, kind, affine) {
            (
                Op::Conv(ConvKernel { weights, bias, relu: None, .. })
                | Op::Fc(FcKernel { weights, bias, relu: None, .. }),
                _,
                Some((a, b)),
            ) => {
                let k = weights.len() / bias.len().max(1);
                for (o, (row, bo)) in weights.chunks_exact_mut(k).zip(bias.iter_mut()).enumerate() {
                    let (ao, sh) = (a[o], b[o]);
                    row.iter_mut().for_each(|w| *w *= ao);
                    *bo = *bo * ao + sh;
                }
                true
            }
            (Op::Affine { scale, shift }, _, Some((a, b))) => {
                for ((s, t), (&ai, &bi)) in
                    scale.iter_mut().zip(shift.iter_mut()).zip(a.iter().zip(b))
                {
                    *s *= ai;
                    *t = *t * ai + bi;
                }
                true
            }
            (
                Op::Conv(ConvKernel { relu: r @ None, .. })
                | Op::Fc(FcKernel { relu: r @ None, .. }),
                LayerKind::ReLU { negative_slope },
                None,
            ) => {
                *r = Some(*negative_slope);
                true
            }
            _ => false,
        };
        if fused {
            last.layers.push(i);
            self.layer_step.push(Some(n - 1));
        }
        fused
    }

    fn layer(&mut self, i: usize, layer: &Layer) -> Result<(), EngineError> {
        let out_shape = self
            .shapes
            .layer_outputs
            .get(i)
            .and_then(|v| v.first())
            .copied()
            .ok_or_else(|| self.err(layer, "no inferred output shape".into()))?;
        let Some(top) = layer.tops.first() else {
            return Err(self.err(layer, "has no top".into()));
        };
        let src = match layer.bottoms.first() {
            Some(b) => Some(
                *self.ids.get(b).ok_or_else(|| self.err(layer, format!("unknown bottom '{b}'")))?,
            ),
            None => None,
        };
        let in_place = layer.bottoms.first() == Some(top);
        let need_src = || src.ok_or_else(|| self.err(layer, "has no bottom".into()));
        match &layer.kind {
            LayerKind::Input(_) => {
                let id = self.new_blob(top, out_shape);
                if self.input.is_none() {
                    self.input = Some(id);
                }
                self.layer_step.push(None);
            }
            LayerKind::Convolution(p) => {
                let s = need_src()?;
                let input = self.blobs[s].shape;
                let k = input.c / p.group.max(1) * p.kernel_h * p.kernel_w;
                let w = self.weights(layer)?;
                let weights = self.tensor(layer, w, 0, p.num_output * k, "kernel")?.to_vec();
                let bias = if p.bias_term {
                    self.tensor(layer, w, 1, p.num_output, "bias")?.to_vec()
                } else {
                    vec![0.0; p.num_output]
                };
                let kernel = ConvKernel::new(p.clone(), input, out_shape, weights, bias);
                let d = self.new_blob(top, out_shape);
                self.push(i, Op::Conv(kernel), vec![s], d);
            }
            LayerKind::InnerProduct(p) => {
                let s = need_src()?;
                let inputs = self.blobs[s].shape.len();
                let w = self.weights(layer)?;
                let weights = self.tensor(layer, w, 0, p.num_output * inputs, "weights")?.to_vec();
                let bias = if p.bias_term {
                    self.tensor(layer, w, 1, p.num_output, "bias")?.to_vec()
                } else {
                    vec![0.0; p.num_output]
                };
                let d = self.new_blob(top, out_shape);
                self.push(
                    i,
                    Op::Fc(FcKernel { inputs, outputs: p.num_output, weights, bias, relu: None }),
                    vec![s],
                    d,
                );
            }
            LayerKind::Pooling(pp) => {
                let s = need_src()?;
                let k = PoolKernel::new(pp, self.blobs[s].shape).map_err(|e| self.err(layer, e))?;
                let d = self.new_blob(top, out_shape);
                self.push(i, Op::Pool(k), vec![s], d);
            }
            LayerKind::Lrn(lp) => {
                let s = need_src()?;
                let k = LrnKernel { p: lp.clone(), shape: self.blobs[s].shape };
                // Even in place, LRN writes a fresh blob (it reads neighbouring channels).
                let d = self.new_blob(top, out_shape);
                self.push(i, Op::Lrn(k), vec![s], d);
            }
            LayerKind::Concat => {
                let mut srcs = Vec::with_capacity(layer.bottoms.len());
                for b in &layer.bottoms {
                    srcs.push(
                        *self
                            .ids
                            .get(b)
                            .ok_or_else(|| self.err(layer, format!("unknown bottom '{b}'")))?,
                    );
                }
                let d = self.new_blob(top, out_shape);
                self.push(i, Op::Concat, srcs, d);
            }
            LayerKind::Dropout => {
                let s = need_src()?;
                if !in_place {
                    self.ids.insert(top.clone(), s);
                }
                self.layer_step.push(None);
            }
            LayerKind::ReLU { .. }
            | LayerKind::BatchNorm { .. }
            | LayerKind::Scale { .. }
            | LayerKind::Softmax => {
                let s = need_src()?;
                let c = out_shape.c;
                let affine: Option<(Vec<f32>, Vec<f32>)> = match &layer.kind {
                    LayerKind::BatchNorm { eps } => {
                        let w = self.weights(layer)?;
                        let mean = self.tensor(layer, w, 0, c, "mean")?;
                        let var = self.tensor(layer, w, 1, c, "variance")?;
                        let sf = match w.get(2).and_then(|t| t.data.first()) {
                            Some(&f) if f != 0.0 => 1.0 / f,
                            Some(_) => 0.0,
                            None => 1.0,
                        };
                        let scale: Vec<f32> =
                            var.iter().map(|v| 1.0 / (v * sf + eps).sqrt()).collect();
                        let shift = mean.iter().zip(&scale).map(|(m, a)| -m * sf * a).collect();
                        Some((scale, shift))
                    }
                    LayerKind::Scale { bias_term } => {
                        let w = self.weights(layer)?;
                        let gamma = self.tensor(layer, w, 0, c, "scale")?.to_vec();
                        let beta = if *bias_term {
                            self.tensor(layer, w, 1, c, "bias")?.to_vec()
                        } else {
                            vec![0.0; c]
                        };
                        Some((gamma, beta))
                    }
                    _ => None,
                };
                if in_place
                    && self.try_fuse(
                        i,
                        s,
                        &layer.kind,
                        affine.as_ref().map(|(a, b)| (a.as_slice(), b.as_slice())),
                    )
                {
                    return Ok(());
                }
                let d = if in_place { s } else { self.new_blob(top, out_shape) };
                let op = match (&layer.kind, affine) {
                    (LayerKind::ReLU { negative_slope }, _) => Op::Relu(*negative_slope),
                    (LayerKind::Softmax, _) => Op::Softmax,
                    (_, Some((scale, shift))) => Op::Affine { scale, shift },
                    _ => return Err(self.err(layer, "unsupported element-wise layer".into())),
                };
                self.push(i, op, vec![s], d);
            }
        }
        Ok(())
    }
}

/// Lets producers of a Concat's inputs write straight into the Concat's buffer.
fn alias_concats(blobs: &mut [BlobView], steps: &mut [Step], input: usize) {
    for ci in 0..steps.len() {
        if !matches!(steps[ci].op, Op::Concat) {
            continue;
        }
        let d = steps[ci].dst;
        let srcs = steps[ci].srcs.clone();
        let mut off = blobs[d].off;
        for &s in &srcs {
            let len = blobs[s].shape.len();
            let own_buffer = blobs.iter().enumerate().all(|(j, b)| j == s || b.buf != blobs[s].buf);
            let once = srcs.iter().filter(|&&x| x == s).count() == 1;
            let writers_ok = steps.iter().enumerate().all(|(j, st)| {
                if st.dst != s && st.dst != d {
                    return true;
                }
                if st.dst == d {
                    return j == ci; // nothing modifies the concat output afterwards
                }
                j < ci
                    && !matches!(st.op, Op::Concat)
                    && st
                        .srcs
                        .iter()
                        .all(|x| !srcs.contains(x) || *x == s && st.srcs.len() == 1 && st.dst == s)
            });
            if s != input && own_buffer && once && writers_ok {
                let old = blobs[s].buf;
                blobs[s].buf = blobs[d].buf;
                blobs[s].off = off;
                debug_assert!(blobs.iter().all(|b| b.buf != old), "aliased buffer still in use");
            }
            off += len;
        }
    }
}

/// Lets blobs whose lifetimes do not overlap share one buffer, so that a step mostly writes
/// memory a recent step used (still in cache) instead of a buffer of its own last touched a
/// forward ago. A buffer lives from the first step that writes it (step 0 for the input) to the
/// last that reads or writes it; two share only when one's last step comes before the other's
/// first (a step never reads and writes the same buffer unless the plan already had it so).
/// Taps are copied out as soon as they are complete, so later reuse cannot spoil them.
fn assign_slots(blobs: &mut [BlobView], steps: &[Step], input: usize) {
    let nbuf = blobs.iter().map(|b| b.buf + 1).max().unwrap_or(0);
    let mut len = vec![0usize; nbuf];
    for b in blobs.iter() {
        len[b.buf] = len[b.buf].max(b.off + b.shape.len());
    }
    let mut span: Vec<Option<(usize, usize)>> = vec![None; nbuf];
    let mut touch = |buf: usize, i: usize| {
        let s = &mut span[buf];
        *s = Some(s.map_or((i, i), |(lo, hi)| (lo.min(i), hi.max(i))));
    };
    touch(blobs[input].buf, 0);
    for (i, st) in steps.iter().enumerate() {
        touch(blobs[st.dst].buf, i);
        for &s in &st.srcs {
            touch(blobs[s].buf, i);
        }
    }
    let mut order: Vec<usize> = (0..nbuf).filter(|&b| span[b].is_some()).collect();
    order.sort_by_key(|&b| span[b].map(|s| s.0));
    // Physical slots: (last step of the current occupant, size).
    let mut slots: Vec<(usize, usize)> = Vec::new();
    let mut slot_of = vec![usize::MAX; nbuf];
    for b in order {
        let Some((lo, hi)) = span[b] else { continue };
        // The free slot closest in size (a larger one first), else a new one.
        let pick = slots
            .iter()
            .enumerate()
            .filter(|(_, (end, _))| *end < lo)
            .min_by_key(|(_, (_, size))| {
                if *size >= len[b] { size - len[b] } else { usize::MAX / 2 + (len[b] - size) }
            })
            .map(|(j, _)| j);
        let j = pick.unwrap_or_else(|| {
            slots.push((0, 0));
            slots.len() - 1
        });
        slots[j] = (hi, slots[j].1.max(len[b]));
        slot_of[b] = j;
    }
    for b in blobs.iter_mut() {
        // Blobs of buffers no step touches keep a slot of their own past the shared ones.
        if slot_of[b.buf] == usize::MAX {
            slot_of[b.buf] = slots.len();
            slots.push((usize::MAX, 0));
        }
        b.buf = slot_of[b.buf];
    }
}

/// Every step reads blobs that live in other buffers than the one it writes, except in-place
/// element-wise steps and Concat inputs aliased into their slot.
fn validate_aliasing(model: &Model, blobs: &[BlobView], steps: &[Step]) -> Result<(), EngineError> {
    for st in steps {
        let dv = blobs[st.dst];
        for &s in &st.srcs {
            let sv = blobs[s];
            if sv.buf != dv.buf {
                continue;
            }
            let ok = match st.op {
                Op::Relu(_) | Op::Affine { .. } | Op::Softmax => s == st.dst,
                Op::Concat => true,
                _ => false,
            };
            if !ok {
                let names: Vec<&str> = st
                    .layers
                    .iter()
                    .filter_map(|&i| model.net.layers.get(i))
                    .map(|l| l.name.as_str())
                    .collect();
                return Err(invalid(
                    model,
                    format!("planner error: step {names:?} reads and writes the same buffer"),
                ));
            }
        }
    }
    Ok(())
}
