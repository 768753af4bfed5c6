//! Executing a plan: one forward over the planned steps, images split across the rayon pool or
//! a single image's steps split across the spinning helpers (see the [module docs](super)).

use gemm::Parallelism;
use rayon::prelude::*;

use super::plan::Op;
use super::spin::{for_chunks, for_parts};
use super::{CpuBackend, ops};
use crate::EngineError;

/// Pooling inputs smaller than this (floats per image) run on one thread at batch 1.
const PAR_MIN_POOL: usize = 1 << 15;

struct SendPtr(*mut f32);
// SAFETY: only used to hand disjoint rows of one output to pool threads.
unsafe impl Sync for SendPtr {}
// SAFETY: the same: disjoint rows only, each written by one thread.
unsafe impl Send for SendPtr {}

impl CpuBackend {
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

    pub(super) fn forward_timed(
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
