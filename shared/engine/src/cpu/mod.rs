//! The CPU backend: a network planned once into a list of fused steps over preallocated
//! buffers, run on a rayon pool of its own.
//!
//! Planning (in [`CpuBackend::new`]):
//! - every blob gets a view `(buffer, channel offset)`; a Concat whose inputs are produced only
//!   for it gets them written straight into its own buffer (no copy);
//! - BatchNorm and Scale that follow a convolution or inner product in place are folded into its
//!   weights and bias, and a following in-place (leaky) ReLU is fused into its output pass;
//! - in-place Dropout is dropped; buffers are allocated once per batch size and reused, and
//!   blobs whose lifetimes do not overlap share one (taps are copied out when complete).
//!
//! Running: a batch of two or more images is split across the rayon pool's threads image by
//! image (each convolution single-threaded, one scratch per thread); a single image runs layer
//! by layer, each step split into bands of rows (or channels) across the caller and helper
//! threads that spin between steps ([`spin`]).
//! A forward runs no step past the one that completes the deepest requested tap.

pub mod conv;
pub mod lrn;
pub mod matmul;
pub mod ops;
pub mod pool;
pub mod simd;
pub mod spin;

use std::collections::HashMap;

use dejavu_net::{BlobShapes, Layer, LayerKind, Model, NetDef, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use crate::{Backend, EngineError};
use conv::ConvKernel;
use lrn::LrnKernel;
use ops::FcKernel;
use pool::PoolKernel;
use spin::{SpinPool, for_chunks, for_parts};

/// Pooling inputs smaller than this (floats per image) run on one thread at batch 1.
const PAR_MIN_POOL: usize = 1 << 15;

struct SendPtr(*mut f32);
// SAFETY: only used to hand disjoint rows of one output to pool threads.
unsafe impl Sync for SendPtr {}
unsafe impl Send for SendPtr {}

/// Where a blob lives: `shape.len()` values per image starting at `off` within each image's
/// `img_len` slice of buffer `buf`.
#[derive(Clone, Copy, Debug)]
struct BlobView {
    buf: usize,
    off: usize,
    shape: Shape,
}

#[derive(Debug)]
enum Op {
    Conv(ConvKernel),
    Fc(FcKernel),
    Pool(PoolKernel),
    Lrn(LrnKernel),
    Relu(f32),
    Affine { scale: Vec<f32>, shift: Vec<f32> },
    Softmax,
    Concat,
}

#[derive(Debug)]
struct Step {
    /// Net layer indices computed by this step, in order.
    layers: Vec<usize>,
    op: Op,
    srcs: Vec<usize>,
    dst: usize,
}

impl Step {
    fn flops(&self) -> u64 {
        match &self.op {
            Op::Conv(k) => k.flops(),
            Op::Fc(k) => k.flops(),
            _ => 0,
        }
    }
}

/// The CPU backend (im2col + GEMM convolutions, see the module docs).
pub struct CpuBackend {
    model: String,
    net: NetDef,
    shapes: BlobShapes,
    threads: usize,
    pool: rayon::ThreadPool,
    /// Runs the parallel parts of batch-1 steps (helpers that spin between steps).
    spin: SpinPool,
    blobs: Vec<BlobView>,
    /// Blob name -> blob id, as of the end of the network.
    blob_ids: HashMap<String, usize>,
    steps: Vec<Step>,
    /// Per net layer: how many steps must run for its output to be complete.
    run_until: Vec<usize>,
    /// Per net layer: whether the state right after it exists (false when fused with a later
    /// layer that writes the same blob).
    observable: Vec<bool>,
    buf_len: Vec<usize>,
    buffers: Vec<Vec<f32>>,
    scratch: Vec<Vec<f32>>,
    scratch_len: usize,
    batch: usize,
    input: usize,
}

impl CpuBackend {
    /// Plans `model` for `threads` worker threads (0: one per core).
    pub fn new(model: &Model, threads: usize) -> Result<Self, EngineError> {
        let threads = if threads == 0 {
            std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
        } else {
            threads
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("dejavu-cpu-{i}"))
            .build()
            .map_err(|e| EngineError::Backend {
                backend: "cpu".into(),
                message: format!("cannot start {threads} threads: {e}"),
            })?;
        let spin = SpinPool::new(threads).map_err(|e| EngineError::Backend {
            backend: "cpu".into(),
            message: format!("cannot start {threads} threads: {e}"),
        })?;
        let shapes = model.net.blob_shapes().map_err(|e| invalid(model, e.to_string()))?;
        let mut p = Planner {
            model,
            shapes: &shapes,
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
        let scratch_len = steps
            .iter()
            .map(|s| match &s.op {
                Op::Conv(k) => k.scratch_len(threads),
                Op::Lrn(k) => k.scratch_len(),
                _ => 0,
            })
            .max()
            .unwrap_or(0);
        Ok(Self {
            model: model.name.clone(),
            net: model.net.clone(),
            shapes,
            threads,
            pool,
            spin,
            blobs,
            blob_ids: ids,
            steps,
            run_until,
            observable,
            buffers: vec![Vec::new(); nbuf],
            buf_len,
            scratch: (0..threads).map(|_| vec![0.0; scratch_len]).collect(),
            scratch_len,
            batch: 0,
            input,
        })
    }

    /// Worker threads of this backend's pool.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Number of planned steps (after fusion), for diagnostics.
    pub fn step_count(&self) -> usize {
        self.steps.len()
    }

    /// Number of activation buffers the plan allocates (blobs with disjoint lifetimes share
    /// one), for diagnostics.
    pub fn buffer_count(&self) -> usize {
        self.buf_len.len()
    }

    /// How many planned steps a forward for these taps runs.
    pub fn steps_for(&self, taps: &[&str]) -> Result<usize, EngineError> {
        Ok(self.resolve(taps)?.1)
    }

    /// Convolution and inner-product FLOPs (2 per multiply-add) per image for these taps.
    pub fn flops_per_image(&self, taps: &[&str]) -> Result<u64, EngineError> {
        let (_, n) = self.resolve(taps)?;
        Ok(self.steps.iter().take(n).map(Step::flops).sum())
    }

    /// Resolves taps to (blob id, steps that complete it) and the number of steps to run.
    fn resolve(&self, taps: &[&str]) -> Result<(Vec<(usize, usize)>, usize), EngineError> {
        let mut ids = Vec::with_capacity(taps.len());
        let mut steps = 0;
        for &name in taps {
            let tap =
                self.shapes.resolve_tap(&self.net, name).map_err(|_| EngineError::UnknownTap {
                    model: self.model.clone(),
                    name: name.to_owned(),
                    valid: self.shapes.tap_names().join(", "),
                })?;
            if !self.observable.get(tap.after_layer).copied().unwrap_or(false) {
                return Err(EngineError::Invalid {
                    model: self.model.clone(),
                    message: format!(
                        "tap '{name}' is the state of blob '{}' inside a fused step (BatchNorm/Scale/ReLU folded into the layer before); tap the blob '{}' instead",
                        tap.blob, tap.blob
                    ),
                });
            }
            let Some(&id) = self.blob_ids.get(&tap.blob) else {
                return Err(invalid_name(
                    &self.model,
                    format!("tap '{name}': blob '{}' has no buffer", tap.blob),
                ));
            };
            let done = self.run_until.get(tap.after_layer).copied().unwrap_or(self.steps.len());
            ids.push((id, done));
            steps = steps.max(done);
        }
        Ok((ids, steps))
    }

    fn ensure_batch(&mut self, batch: usize) {
        if self.batch == batch {
            return;
        }
        for (buf, &len) in self.buffers.iter_mut().zip(&self.buf_len) {
            *buf = vec![0.0; len * batch];
        }
        self.batch = batch;
    }

    fn run_step(
        &self,
        i: usize,
        buffers: &[Vec<f32>],
        dst_data: &mut [f32],
        scratch: &mut [Vec<f32>],
        batch: usize,
    ) {
        let Some(step) = self.steps.get(i) else { return };
        let dv = self.blobs[step.dst];
        let dst_len = self.buf_len[dv.buf];
        let src_view = step.srcs.first().map(|&s| self.blobs[s]);
        // Copy the source of an out-of-place element-wise step into its destination first.
        if matches!(step.op, Op::Relu(_) | Op::Affine { .. } | Op::Softmax)
            && let Some(sv) = src_view
            && (sv.buf != dv.buf || sv.off != dv.off)
        {
            let src = &buffers[sv.buf];
            let sl = self.buf_len[sv.buf];
            for n in 0..batch {
                dst_data[n * dst_len + dv.off..n * dst_len + dv.off + dv.shape.len()]
                    .copy_from_slice(&src[n * sl + sv.off..n * sl + sv.off + sv.shape.len()]);
            }
        }
        let src: &[f32] = src_view.map(|sv| buffers[sv.buf].as_slice()).unwrap_or(&[]);
        let (src_len, src_off, src_n) =
            src_view.map(|sv| (self.buf_len[sv.buf], sv.off, sv.shape.len())).unwrap_or((0, 0, 0));
        let x_of = |n: usize| &src[n * src_len + src_off..n * src_len + src_off + src_n];
        let threads = self.threads;
        match &step.op {
            Op::Fc(k) => {
                k.run(&src[src_off..], src_len, dst_data, dst_len, dv.off, batch, threads);
            }
            Op::Concat => {
                let mut off = dv.off;
                for &s in &step.srcs {
                    let sv = self.blobs[s];
                    let plane = sv.shape.len();
                    if sv.buf != dv.buf {
                        let sb = &buffers[sv.buf];
                        let sl = self.buf_len[sv.buf];
                        for n in 0..batch {
                            dst_data[n * dst_len + off..n * dst_len + off + plane]
                                .copy_from_slice(&sb[n * sl + sv.off..n * sl + sv.off + plane]);
                        }
                    }
                    off += plane;
                }
            }
            op => {
                let f = |n: usize, y: &mut [f32], scr: &mut [f32], par: Parallelism| match op {
                    Op::Conv(k) => k.run(
                        x_of(n),
                        y,
                        scr,
                        if matches!(par, Parallelism::None) { 1 } else { threads },
                    ),
                    Op::Pool(k) => {
                        let (ip, op_) = (k.input.h * k.input.w, k.output.h * k.output.w);
                        // Split channels across the threads only when there is enough work
                        // to pay for the fork-join.
                        let parts =
                            if matches!(par, Parallelism::None) || k.input.len() < PAR_MIN_POOL {
                                1
                            } else {
                                threads.min(k.input.c)
                            };
                        if parts <= 1 {
                            k.run_channels(x_of(n), y);
                        } else if k.splits_rows() && k.output.h >= parts {
                            // Bands of output rows, as the convolutions split theirs: each
                            // thread mostly reads what it wrote.
                            let oh = k.output.h;
                            let rows = oh.div_ceil(parts);
                            let yp = SendPtr(y.as_mut_ptr());
                            let (x, yp) = (x_of(n), &yp);
                            for_parts(oh.div_ceil(rows), |part| {
                                // SAFETY: parts write disjoint rows of y, which holds the
                                // whole output (dv.shape.len() floats).
                                unsafe {
                                    k.run_rows(x, yp.0, part * rows, ((part + 1) * rows).min(oh))
                                }
                            });
                        } else {
                            let per = k.input.c.div_ceil(parts);
                            let x = x_of(n);
                            for_chunks(y, per * op_, |i, yc| {
                                k.run_channels(&x[i * per * ip..], yc)
                            });
                        }
                    }
                    Op::Lrn(k) => k.run(x_of(n), y, scr),
                    Op::Relu(s) => ops::relu(y, *s),
                    Op::Affine { scale, shift } => {
                        ops::channel_affine(y, dv.shape.h * dv.shape.w, scale, shift)
                    }
                    Op::Softmax => ops::softmax(y, dv.shape.c, dv.shape.h * dv.shape.w),
                    Op::Fc(_) | Op::Concat => {}
                };
                let len = dv.shape.len();
                if batch >= 2 && threads >= 2 {
                    let per = batch.div_ceil(threads);
                    dst_data
                        .par_chunks_mut(per * dst_len)
                        .zip(scratch.par_iter_mut())
                        .enumerate()
                        .for_each(|(g, (chunk, scr))| {
                            for (j, img) in chunk.chunks_mut(dst_len).enumerate() {
                                f(
                                    g * per + j,
                                    &mut img[dv.off..dv.off + len],
                                    scr,
                                    Parallelism::None,
                                );
                            }
                        });
                } else if let Some(scr) = scratch.first_mut() {
                    for n in 0..batch {
                        f(
                            n,
                            &mut dst_data[n * dst_len + dv.off..n * dst_len + dv.off + len],
                            scr,
                            Parallelism::Rayon(threads),
                        );
                    }
                }
            }
        }
    }
}

impl Backend for CpuBackend {
    fn name(&self) -> String {
        format!("cpu ({} thread{})", self.threads, if self.threads == 1 { "" } else { "s" })
    }

    fn forward(
        &mut self,
        input: &[f32],
        batch: usize,
        taps: &[&str],
    ) -> Result<Vec<Vec<f32>>, EngineError> {
        self.forward_timed(input, batch, taps, None)
    }
}

impl CpuBackend {
    /// Runs one forward and returns, per planned step, its layer names, milliseconds for the
    /// whole batch and achieved GFLOP/s (profiling: `dejavu bench --profile`).
    pub fn profile_steps(
        &mut self,
        input: &[f32],
        batch: usize,
        taps: &[&str],
    ) -> Result<Vec<(String, f64, f64)>, EngineError> {
        let mut times = Vec::new();
        self.forward_timed(input, batch, taps, Some(&mut times))?;
        Ok(times
            .into_iter()
            .filter_map(|(i, ms)| {
                let st = self.steps.get(i)?;
                let names: Vec<&str> = st
                    .layers
                    .iter()
                    .filter_map(|&l| self.net.layers.get(l))
                    .map(|l| l.name.as_str())
                    .collect();
                let gf = st.flops() as f64 * batch as f64 / (ms * 1e6);
                Some((names.join("+"), ms, gf))
            })
            .collect())
    }

    fn forward_timed(
        &mut self,
        input: &[f32],
        batch: usize,
        taps: &[&str],
        mut times: Option<&mut Vec<(usize, f64)>>,
    ) -> Result<Vec<Vec<f32>>, EngineError> {
        let (ids, nsteps) = self.resolve(taps)?;
        let iv = self.blobs[self.input];
        let expected = batch * iv.shape.len();
        if input.len() != expected {
            return Err(EngineError::InputSize {
                model: self.model.clone(),
                got: input.len(),
                expected,
                batch,
                shape: iv.shape.to_string(),
            });
        }
        if batch == 0 {
            return Ok(vec![Vec::new(); taps.len()]);
        }
        self.ensure_batch(batch);
        {
            let il = self.buf_len[iv.buf];
            let buf = &mut self.buffers[iv.buf];
            for (n, img) in input.chunks_exact(iv.shape.len()).enumerate() {
                buf[n * il + iv.off..n * il + iv.off + iv.shape.len()].copy_from_slice(img);
            }
        }
        let mut scratch = std::mem::take(&mut self.scratch);
        if scratch.iter().any(|s| s.len() < self.scratch_len) {
            scratch = (0..self.threads).map(|_| vec![0.0; self.scratch_len]).collect();
        }
        let mut buffers = std::mem::take(&mut self.buffers);
        let mut out = vec![Vec::new(); ids.len()];
        {
            let this = &*self;
            // Buffers are shared by blobs whose lifetimes do not overlap (see `assign_slots`):
            // a tap is copied out as soon as the steps that complete it have run.
            let copy_taps = |done: usize, buffers: &[Vec<f32>], out: &mut [Vec<f32>]| {
                for (o, &(id, d)) in out.iter_mut().zip(&ids) {
                    if d == done {
                        *o = this.blob_data(id, buffers, batch);
                    }
                }
            };
            copy_taps(0, &buffers, &mut out);
            let mut run = || {
                for i in 0..nsteps {
                    let Some(step) = this.steps.get(i) else { break };
                    let buf = this.blobs[step.dst].buf;
                    let mut dst = std::mem::take(&mut buffers[buf]);
                    let t0 = times.is_some().then(std::time::Instant::now);
                    this.run_step(i, &buffers, &mut dst, &mut scratch, batch);
                    buffers[buf] = dst;
                    if let (Some(t), Some(t0)) = (times.as_deref_mut(), t0) {
                        t.push((i, t0.elapsed().as_secs_f64() * 1e3));
                    }
                    copy_taps(i + 1, &buffers, &mut out);
                }
            };
            if batch == 1 {
                // One image: each step split across the spinning helpers and this thread.
                let _active = this.spin.activate();
                run();
            } else {
                // Images split across the rayon pool; one `install` for the whole forward.
                this.pool.install(run);
            }
        }
        self.buffers = buffers;
        self.scratch = scratch;
        Ok(out)
    }

    /// A copy of blob `id` for the whole batch.
    fn blob_data(&self, id: usize, buffers: &[Vec<f32>], batch: usize) -> Vec<f32> {
        let v = self.blobs[id];
        let l = self.buf_len[v.buf];
        let buf = &buffers[v.buf];
        let mut o = Vec::with_capacity(batch * v.shape.len());
        for n in 0..batch {
            o.extend_from_slice(&buf[n * l + v.off..n * l + v.off + v.shape.len()]);
        }
        o
    }
}

fn invalid(model: &Model, message: String) -> EngineError {
    EngineError::Invalid { model: model.name.clone(), message }
}

fn invalid_name(model: &str, message: String) -> EngineError {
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
