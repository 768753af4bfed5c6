//! Convolution as im2col + GEMM (the `gemm` crate), one image at a time, with groups.
//!
//! For image `x` (`C_in x H x W`) and group `g`, the group's input channels are unrolled into a
//! `K x N` column matrix (`K = C_in/groups * kh * kw`, `N = OH * OW`; row `(c, ki, kj)`, column
//! `(oh, ow)`), and the group's output is `W_g (C_out/groups x K) * col`. A 1x1 convolution with
//! stride 1 and no padding needs no unrolling: the input already is the column matrix.
//! Bias and the activation are applied in one pass over the output afterwards.

use dejavu_net::{ConvParams, Shape};
use gemm::Parallelism;

/// A convolution ready to run: weights as `[C_out, K]` rows (BatchNorm/Scale possibly folded in).
#[derive(Clone, Debug)]
pub struct ConvKernel {
    pub p: ConvParams,
    pub input: Shape,
    pub output: Shape,
    /// `[num_output, c_in / group * kh * kw]`, row-major.
    pub weights: Vec<f32>,
    /// Per output channel; zeros when the layer has no bias.
    pub bias: Vec<f32>,
    /// Fused activation: `None`, or a ReLU with this negative slope (0 for plain ReLU).
    pub relu: Option<f32>,
}

impl ConvKernel {
    /// Rows of the column matrix of one group.
    pub fn k(&self) -> usize {
        self.input.c / self.p.group * self.p.kernel_h * self.p.kernel_w
    }
    /// Columns of the column matrix (output pixels).
    pub fn n(&self) -> usize {
        self.output.h * self.output.w
    }
    /// Whether the input can be used as the column matrix directly.
    pub fn is_pointwise(&self) -> bool {
        let p = &self.p;
        p.kernel_h == 1 && p.kernel_w == 1 && p.stride_h == 1 && p.stride_w == 1 && p.pad_h == 0 && p.pad_w == 0
    }
    /// Scratch floats one image needs (0 for pointwise convolutions).
    pub fn scratch_len(&self) -> usize {
        if self.is_pointwise() { 0 } else { self.k() * self.n() }
    }
    /// Multiply-adds times two, per image.
    pub fn flops(&self) -> u64 {
        2 * (self.output.c * self.k() * self.n()) as u64
    }

    /// Runs one image: `x` is `C_in*H*W`, `y` is `C_out*OH*OW`, `scratch` at least `scratch_len()`.
    pub fn run(&self, x: &[f32], y: &mut [f32], scratch: &mut [f32], par: Parallelism) {
        let groups = self.p.group;
        let cin_g = self.input.c / groups;
        let cout_g = self.output.c / groups;
        let k = self.k();
        let n = self.n();
        let in_plane = self.input.h * self.input.w;
        for g in 0..groups {
            let xg = &x[g * cin_g * in_plane..(g + 1) * cin_g * in_plane];
            let col: &[f32] = if self.is_pointwise() {
                xg
            } else {
                let col = &mut scratch[..k * n];
                im2col(xg, cin_g, self.input, &self.p, self.output, col);
                col
            };
            let wg = &self.weights[g * cout_g * k..(g + 1) * cout_g * k];
            let yg = &mut y[g * cout_g * n..(g + 1) * cout_g * n];
            matmul(cout_g, n, k, wg, col, yg, par);
        }
        bias_act(y, n, &self.bias, self.relu);
    }
}

/// `c (m x n) = a (m x k) * b (k x n)`, all row-major and contiguous.
pub fn matmul(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], c: &mut [f32], par: Parallelism) {
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n, "matmul: operand too short");
    // SAFETY: the asserts above bound every access gemm makes for these sizes and strides;
    // `c` does not alias `a` or `b` (distinct borrows).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            n as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// Adds a per-channel bias to `y` (channels of `plane` values) and applies an optional
/// (leaky) ReLU, in one pass.
pub fn bias_act(y: &mut [f32], plane: usize, bias: &[f32], relu: Option<f32>) {
    for (ch, b) in y.chunks_exact_mut(plane).zip(bias) {
        let b = *b;
        match relu {
            None => ch.iter_mut().for_each(|v| *v += b),
            Some(s) if s == 0.0 => ch.iter_mut().for_each(|v| *v = (*v + b).max(0.0)),
            Some(s) => ch.iter_mut().for_each(|v| {
                let t = *v + b;
                *v = if t > 0.0 { t } else { t * s };
            }),
        }
    }
}

/// Unrolls `channels` input planes into the `K x N` column matrix `col`.
pub fn im2col(x: &[f32], channels: usize, input: Shape, p: &ConvParams, output: Shape, col: &mut [f32]) {
    let (h, w) = (input.h as isize, input.w as isize);
    let (oh, ow) = (output.h, output.w);
    let (sh, sw) = (p.stride_h as isize, p.stride_w as isize);
    let (ph, pw) = (p.pad_h as isize, p.pad_w as isize);
    let n = oh * ow;
    let mut row = 0;
    for c in 0..channels {
        let plane = &x[c * input.h * input.w..(c + 1) * input.h * input.w];
        for ki in 0..p.kernel_h as isize {
            for kj in 0..p.kernel_w as isize {
                let dst = &mut col[row * n..(row + 1) * n];
                row += 1;
                // Valid output columns: 0 <= ow*sw - pw + kj < w.
                let lo = if pw - kj > 0 { ((pw - kj + sw - 1) / sw) as usize } else { 0 };
                let hi_raw = (w + pw - kj + sw - 1) / sw; // first invalid column
                let hi = hi_raw.clamp(0, ow as isize) as usize;
                let lo = lo.min(hi);
                for o in 0..oh {
                    let ih = o as isize * sh - ph + ki;
                    let d = &mut dst[o * ow..(o + 1) * ow];
                    if ih < 0 || ih >= h {
                        d.fill(0.0);
                        continue;
                    }
                    let src = &plane[ih as usize * input.w..(ih as usize + 1) * input.w];
                    d[..lo].fill(0.0);
                    d[hi..].fill(0.0);
                    let iw0 = lo as isize * sw - pw + kj;
                    if sw == 1 {
                        let s = iw0 as usize;
                        d[lo..hi].copy_from_slice(&src[s..s + (hi - lo)]);
                    } else {
                        for (j, v) in d[lo..hi].iter_mut().enumerate() {
                            *v = src[(iw0 + j as isize * sw) as usize];
                        }
                    }
                }
            }
        }
    }
}
