//! The small layers: inner product (GEMM over the batch), per-channel affine (BatchNorm and
//! Scale that could not be folded), (leaky) ReLU, softmax across channels.

use gemm::Parallelism;
use rayon::prelude::*;

/// A fully connected layer: `y = W x + b` on the input flattened in C,H,W order.
#[derive(Clone, Debug)]
pub struct FcKernel {
    pub inputs: usize,
    pub outputs: usize,
    /// `[outputs, inputs]`, row-major.
    pub weights: Vec<f32>,
    pub bias: Vec<f32>,
    pub relu: Option<f32>,
}

impl FcKernel {
    pub fn flops(&self) -> u64 {
        2 * (self.inputs * self.outputs) as u64
    }

    /// Runs a whole batch: `x` holds `batch` rows of `inputs` at stride `x_stride`, `y` rows of
    /// `outputs` at `y_stride`. The output neurons are split across `threads` workers, each a
    /// single-threaded GEMM, so every weight is read from memory once per batch.
    pub fn run(&self, x: &[f32], x_stride: usize, y: &mut [f32], y_stride: usize, y_off: usize, batch: usize, threads: usize) {
        let (k, n) = (self.inputs, self.outputs);
        assert!(batch == 0 || (x.len() >= (batch - 1) * x_stride + k && y.len() >= (batch - 1) * y_stride + y_off + n), "fc: operand too short");
        let chunk = n.div_ceil(threads.max(1)).next_multiple_of(16).max(16);
        let yp = SendPtr(y.as_mut_ptr());
        (0..n.div_ceil(chunk)).into_par_iter().for_each(|ci| {
            let yp = &yp;
            let j0 = ci * chunk;
            let cols = chunk.min(n - j0);
            // SAFETY: dst (batch x cols at row stride y_stride, columns y_off+j0..) lies inside
            // `y` (assert above); chunks write disjoint columns; lhs/rhs lie inside `x` and the
            // weights (`weights` is outputs x inputs).
            unsafe {
                gemm::gemm(
                    batch,
                    cols,
                    k,
                    yp.0.add(y_off + j0),
                    1,
                    y_stride as isize,
                    false,
                    x.as_ptr(),
                    1,
                    x_stride as isize,
                    self.weights.as_ptr().add(j0 * k),
                    k as isize,
                    1,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    Parallelism::None,
                );
            }
        });
        for b in 0..batch {
            let row = &mut y[b * y_stride + y_off..b * y_stride + y_off + n];
            super::conv::bias_act(row, 1, &self.bias, self.relu);
        }
    }
}

struct SendPtr(*mut f32);
// SAFETY: used only to hand disjoint output columns to parallel GEMM calls.
unsafe impl Sync for SendPtr {}
unsafe impl Send for SendPtr {}

/// `y = x * scale[c] + shift[c]` per channel, in place.
pub fn channel_affine(y: &mut [f32], plane: usize, scale: &[f32], shift: &[f32]) {
    for ((ch, &a), &b) in y.chunks_exact_mut(plane).zip(scale).zip(shift) {
        ch.iter_mut().for_each(|v| *v = *v * a + b);
    }
}

/// (Leaky) ReLU in place.
pub fn relu(y: &mut [f32], slope: f32) {
    if slope == 0.0 {
        y.iter_mut().for_each(|v| *v = v.max(0.0));
    } else {
        y.iter_mut().for_each(|v| {
            if *v < 0.0 {
                *v *= slope
            }
        });
    }
}

/// Softmax across channels at every spatial position, in place (`C x plane` values).
pub fn softmax(y: &mut [f32], channels: usize, plane: usize) {
    for p in 0..plane {
        let mut m = f32::MIN;
        for c in 0..channels {
            m = m.max(y[c * plane + p]);
        }
        let mut s = 0.0f32;
        for c in 0..channels {
            let e = (y[c * plane + p] - m).exp();
            y[c * plane + p] = e;
            s += e;
        }
        for c in 0..channels {
            y[c * plane + p] /= s;
        }
    }
}
