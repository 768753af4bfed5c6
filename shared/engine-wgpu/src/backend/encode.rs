//! One encoder per plan op: each turns an [`Op`] into its kernel dispatches (parameter block,
//! bindings, workgroup counts), checked against the adapter's limits. The bind groups are made
//! afterwards, once every parameter block has its place in the uniform buffer.

use std::collections::BTreeMap;

use dejavu_engine::EngineError;
use dejavu_net::{LrnParams, Model};

use super::{Chunk, FC_MAX_BATCH, FC_ROWS, Kernels, MAX_GROUPS, PARAM_WORDS, groups_1d, u};
use crate::GpuError;
use crate::device::Gpu;
use crate::plan::{self, ConvGeom, Op, Plan, Step, View};

/// One binding of a dispatch, resolved to a buffer when the bind groups are made.
pub(super) enum Bind {
    /// Activation buffer (physical index).
    Buf(usize),
    /// Per-channel (scale, shift) buffer, index into [`Encoder::posts`].
    Post(usize),
    /// Weight chunk `.1` of convolution `.0` (index into [`Encoder::conv_chunks`]).
    Weights(usize, usize),
    /// This dispatch's parameter block in the uniform buffer.
    Params,
}

/// A dispatch waiting for its bind group.
pub(super) struct Pending {
    pub(super) layer: String,
    pub(super) pipeline: wgpu::ComputePipeline,
    pub(super) params: [u32; PARAM_WORDS],
    pub(super) binds: Vec<Bind>,
    pub(super) groups: [u32; 3],
}

/// A leaky ReLU's parameters as kernel words: (enabled, negative slope).
fn relu_words(relu: Option<f32>) -> [u32; 2] {
    [u32::from(relu.is_some()), f32::to_bits(relu.unwrap_or(0.0))]
}

/// Collects the dispatches of one plan at one batch size.
pub(super) struct Encoder<'a> {
    gpu: &'a Gpu,
    kernels: &'a mut Kernels,
    weights: &'a BTreeMap<String, Vec<Chunk>>,
    plan: &'a Plan,
    model: &'a Model,
    batch: usize,
    /// The dispatches, in plan order.
    pub(super) pending: Vec<Pending>,
    /// Per-channel (scale, shift) of each convolution and element-wise step.
    pub(super) posts: Vec<Vec<[f32; 2]>>,
    /// Weight chunks of each convolution, in plan order.
    pub(super) conv_chunks: Vec<&'a [Chunk]>,
}

impl<'a> Encoder<'a> {
    pub(super) fn new(
        gpu: &'a Gpu,
        kernels: &'a mut Kernels,
        weights: &'a BTreeMap<String, Vec<Chunk>>,
        plan: &'a Plan,
        model: &'a Model,
        batch: usize,
    ) -> Self {
        Self {
            gpu,
            kernels,
            weights,
            plan,
            model,
            batch,
            pending: Vec::new(),
            posts: Vec::new(),
            conv_chunks: Vec::new(),
        }
    }

    /// The physical buffer holding view `v`.
    pub(super) fn phys(&self, v: &View) -> Result<usize, EngineError> {
        self.plan
            .phys_of_root
            .get(v.root)
            .copied()
            .ok_or_else(|| plan::invalid(self.model, format!("root {} has no buffer", v.root)))
    }

    /// A view strides by its root's per-image length, not by the (possibly larger) buffer's.
    fn view_stride(&self, v: &View) -> Result<usize, EngineError> {
        self.plan
            .roots
            .get(v.root)
            .copied()
            .ok_or_else(|| plan::invalid(self.model, format!("root {} missing", v.root)))
    }

    fn push(
        &mut self,
        step: &Step,
        pipeline: wgpu::ComputePipeline,
        words: &[u32],
        binds: Vec<Bind>,
        groups: [u32; 3],
    ) {
        let mut params = [0u32; PARAM_WORDS];
        for (p, w) in params.iter_mut().zip(words) {
            *p = *w;
        }
        self.pending.push(Pending { layer: step.layer.clone(), pipeline, params, binds, groups });
    }

    /// Encodes one step.
    pub(super) fn step(&mut self, step: &Step) -> Result<(), EngineError> {
        match &step.op {
            Op::Conv { layer, geom, src, dst, post, relu } => {
                self.conv(step, layer, geom, (src, dst), post, *relu)
            }
            Op::Pool { src, dst, max, kh, kw, sh, sw, ph, pw } => {
                self.pool(step, (src, dst), *max, [*kh, *kw, *sh, *sw, *ph, *pw])
            }
            Op::Lrn { src, dst, p } => self.lrn(step, (src, dst), p),
            Op::Eltwise { view, post, relu } => self.eltwise(step, view, post, *relu),
            Op::Softmax { view } => self.softmax(step, view),
            Op::Copy { src, dst } => self.copy(step, (src, dst)),
        }
    }

    /// A convolution or inner product: one dispatch per weight chunk, as a matrix-vector
    /// product per image where the kernel covers the whole input and the output is 1x1.
    fn conv(
        &mut self,
        step: &Step,
        layer: &str,
        geom: &ConvGeom,
        (src, dst): (&View, &View),
        post: &[[f32; 2]],
        relu: Option<f32>,
    ) -> Result<(), EngineError> {
        let (gpu, batch) = (self.gpu, self.batch);
        let weights = self.weights;
        let chunks = weights.get(layer).ok_or_else(|| {
            plan::invalid(self.model, format!("layer '{layer}': weights not uploaded"))
        })?;
        let pipe = self.kernels.conv(&gpu.device, geom.kh, geom.kw);
        self.posts.push(post.to_vec());
        let post_idx = self.posts.len() - 1;
        self.conv_chunks.push(chunks);
        let wi = self.conv_chunks.len() - 1;
        let (i, o) = (geom.input, geom.output);
        let cin_g = i.c / geom.group;
        let cout_g = o.c / geom.group;
        let n = batch * o.h * o.w;
        // A whole-input kernel with a 1x1 output is a matrix-vector product per image.
        let gemv = batch <= FC_MAX_BATCH
            && o.h == 1
            && o.w == 1
            && geom.kh == i.h
            && geom.kw == i.w
            && geom.ph == 0
            && geom.pw == 0
            && geom.group == 1;
        let [relu_on, slope] = relu_words(relu);
        for (ci, c) in chunks.iter().enumerate() {
            let m_first = c.group * cout_g + c.r0;
            let binds = vec![
                Bind::Buf(self.phys(src)?),
                Bind::Weights(wi, ci),
                Bind::Post(post_idx),
                Bind::Buf(self.phys(dst)?),
                Bind::Params,
            ];
            if gemv {
                let words = [
                    u(geom.k()),
                    u(c.rows),
                    u(batch),
                    u(src.off),
                    u(self.view_stride(src)?),
                    u(dst.off + m_first),
                    u(self.view_stride(dst)?),
                    u(m_first),
                    relu_on,
                    slope,
                ];
                let groups = [u(c.rows.div_ceil(FC_ROWS)), 1, 1];
                if groups[0] > MAX_GROUPS {
                    return Err(GpuError::Limit {
                        adapter: gpu.describe(),
                        message: format!("layer '{layer}' needs {groups:?} workgroups"),
                    }
                    .into());
                }
                let fc = self.kernels.fc.clone();
                self.push(step, fc, &words, binds, groups);
                continue;
            }
            let words = [
                u(cin_g),
                u(i.h),
                u(i.w),
                u(o.h),
                u(o.w),
                u(geom.sh),
                u(geom.sw),
                u(geom.ph),
                u(geom.pw),
                u(c.rows),
                u(geom.k()),
                u(n),
                u(src.off + c.group * cin_g * i.h * i.w),
                u(self.view_stride(src)?),
                u(dst.off + m_first * o.h * o.w),
                u(self.view_stride(dst)?),
                u(m_first),
                relu_on,
                slope,
            ];
            let groups = [u(n.div_ceil(64)), u(c.rows.div_ceil(64)), 1];
            if groups[0] > MAX_GROUPS || groups[1] > MAX_GROUPS {
                return Err(GpuError::Limit {
                    adapter: gpu.describe(),
                    message: format!(
                        "layer '{layer}' needs {groups:?} workgroups at batch {batch}"
                    ),
                }
                .into());
            }
            self.push(step, pipe.clone(), &words, binds, groups);
        }
        Ok(())
    }

    /// Max or average pooling; `window` is `[kh, kw, sh, sw, ph, pw]`.
    fn pool(
        &mut self,
        step: &Step,
        (src, dst): (&View, &View),
        max: bool,
        window: [usize; 6],
    ) -> Result<(), EngineError> {
        let [kh, kw, sh, sw, ph, pw] = window;
        let (i, o) = (src.shape, dst.shape);
        let total = self.batch * o.len();
        let words = [
            u(total),
            u(i.c),
            u(i.h),
            u(i.w),
            u(o.h),
            u(o.w),
            u(kh),
            u(kw),
            u(sh),
            u(sw),
            u(ph),
            u(pw),
            u32::from(!max),
            u(src.off),
            u(self.view_stride(src)?),
            u(dst.off),
            u(self.view_stride(dst)?),
        ];
        let binds = vec![Bind::Buf(self.phys(src)?), Bind::Buf(self.phys(dst)?), Bind::Params];
        let pool = self.kernels.pool.clone();
        self.push(step, pool, &words, binds, groups_1d(total));
        Ok(())
    }

    /// Local response normalisation across channels.
    fn lrn(
        &mut self,
        step: &Step,
        (src, dst): (&View, &View),
        p: &LrnParams,
    ) -> Result<(), EngineError> {
        let s = src.shape;
        let total = self.batch * s.len();
        let words = [
            u(total),
            u(s.c),
            u(s.h * s.w),
            u(p.local_size),
            u(src.off),
            u(self.view_stride(src)?),
            u(dst.off),
            u(self.view_stride(dst)?),
            f32::to_bits(p.alpha / p.local_size as f32),
            f32::to_bits(p.beta),
            f32::to_bits(p.k),
        ];
        let binds = vec![Bind::Buf(self.phys(src)?), Bind::Buf(self.phys(dst)?), Bind::Params];
        let lrn = self.kernels.lrn.clone();
        self.push(step, lrn, &words, binds, groups_1d(total));
        Ok(())
    }

    /// In place: per-channel scale and shift, then leaky ReLU.
    fn eltwise(
        &mut self,
        step: &Step,
        view: &View,
        post: &[[f32; 2]],
        relu: Option<f32>,
    ) -> Result<(), EngineError> {
        let s = view.shape;
        let total = self.batch * s.len();
        self.posts.push(post.to_vec());
        let [relu_on, slope] = relu_words(relu);
        let words = [
            u(total),
            u(s.c),
            u(s.h * s.w),
            u(view.off),
            u(self.view_stride(view)?),
            relu_on,
            slope,
        ];
        let binds =
            vec![Bind::Buf(self.phys(view)?), Bind::Post(self.posts.len() - 1), Bind::Params];
        let eltwise = self.kernels.eltwise.clone();
        self.push(step, eltwise, &words, binds, groups_1d(total));
        Ok(())
    }

    /// In place, across channels.
    fn softmax(&mut self, step: &Step, view: &View) -> Result<(), EngineError> {
        let s = view.shape;
        let total = self.batch * s.h * s.w;
        let words = [u(total), u(s.c), u(s.h * s.w), u(view.off), u(self.view_stride(view)?)];
        let binds = vec![Bind::Buf(self.phys(view)?), Bind::Params];
        let softmax = self.kernels.softmax.clone();
        self.push(step, softmax, &words, binds, groups_1d(total));
        Ok(())
    }

    /// A copy between two buffers (a Concat bottom its producer cannot write in place).
    fn copy(&mut self, step: &Step, (src, dst): (&View, &View)) -> Result<(), EngineError> {
        if self.phys(src)? == self.phys(dst)? {
            return Err(plan::invalid(
                self.model,
                format!("layer '{}': copy within one buffer is not supported", step.layer),
            ));
        }
        let len = src.shape.len();
        let total = self.batch * len;
        let words = [
            u(total),
            u(len),
            u(src.off),
            u(self.view_stride(src)?),
            u(dst.off),
            u(self.view_stride(dst)?),
        ];
        let binds = vec![Bind::Buf(self.phys(src)?), Bind::Buf(self.phys(dst)?), Bind::Params];
        let copy = self.kernels.copy.clone();
        self.push(step, copy, &words, binds, groups_1d(total));
        Ok(())
    }
}
