//! The small layers: inner product (GEMM over the batch), per-channel affine (BatchNorm and
//! Scale that could not be folded), (leaky) ReLU, softmax across channels.

use gemm::Parallelism;
use rayon::prelude::*;

/// A fully connected layer: `y = W x + b` on the input flattened in C,H,W order.
#[derive(Clone, Debug)]
pub struct FcKernel {
    /// Input values per image.
    pub inputs: usize,
    /// Output neurons.
    pub outputs: usize,
    /// `[outputs, inputs]`, row-major.
    pub weights: Vec<f32>,
    /// Per output neuron; zeros when the layer has no bias.
    pub bias: Vec<f32>,
    /// Fused activation: `None`, or a ReLU with this negative slope (0 for plain ReLU).
    pub relu: Option<f32>,
}

impl FcKernel {
    /// FLOPs per image (2 per multiply-add).
    pub fn flops(&self) -> u64 {
        2 * (self.inputs * self.outputs) as u64
    }

    /// Runs a whole batch: `x` holds `batch` rows of `inputs` at stride `x_stride`, `y` rows of
    /// `outputs` at `y_stride`. The output neurons are split across `threads` workers, each a
    /// single-threaded GEMM, so every weight is read from memory once per batch.
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        x: &[f32],
        x_stride: usize,
        y: &mut [f32],
        y_stride: usize,
        y_off: usize,
        batch: usize,
        threads: usize,
    ) {
        let (k, n) = (self.inputs, self.outputs);
        assert!(
            batch == 0
                || (x.len() >= (batch - 1) * x_stride + k
                    && y.len() >= (batch - 1) * y_stride + y_off + n),
            "fc: operand too short"
        );
        if batch == 1 {
            // One image: a matrix-vector product, memory-bound on the weights. Each thread
            // streams its own contiguous block of weight rows once.
            let yr = &mut y[y_off..y_off + n];
            let x = &x[..k];
            let per = n.div_ceil(threads.max(1)).next_multiple_of(4).max(4);
            if threads <= 1 || n <= per {
                gemv(&self.weights, k, x, yr);
            } else {
                super::spin::for_chunks(yr, per, |i, yc| {
                    gemv(&self.weights[i * per * k..], k, x, yc)
                });
            }
            super::conv::bias_act(yr, 1, &self.bias, self.relu);
            return;
        }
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

/// `y[j] = dot(w[j*k .. (j+1)*k], x)` for every row of `w` (row-major, `y.len()` rows of `k`):
/// four rows at a time with 16-wide partial sums, compiled for AVX-512 when present.
pub fn gemv(w: &[f32], k: usize, x: &[f32], y: &mut [f32]) {
    assert!(w.len() >= y.len() * k && x.len() >= k, "gemv: operand too short");
    super::simd::simd(
        #[inline(always)]
        || {
            let x = &x[..k];
            let mut ys = y.chunks_exact_mut(4);
            let mut rows = w.chunks_exact(4 * k);
            for (y4, r4) in (&mut ys).zip(&mut rows) {
                let (a, r) = r4.split_at(k);
                let (b, r) = r.split_at(k);
                let (c, d) = r.split_at(k);
                let mut acc = [[0.0f32; 16]; 4];
                let xs = x.chunks_exact(16);
                let tail = xs.remainder();
                for ((((xv, av), bv), cv), dv) in xs
                    .zip(a.chunks_exact(16))
                    .zip(b.chunks_exact(16))
                    .zip(c.chunks_exact(16))
                    .zip(d.chunks_exact(16))
                {
                    for l in 0..16 {
                        acc[0][l] += av[l] * xv[l];
                        acc[1][l] += bv[l] * xv[l];
                        acc[2][l] += cv[l] * xv[l];
                        acc[3][l] += dv[l] * xv[l];
                    }
                }
                let t0 = k - tail.len();
                for (i, (o, row)) in y4.iter_mut().zip([a, b, c, d]).enumerate() {
                    let mut s = acc[i].iter().sum::<f32>();
                    for (wv, xv) in row[t0..].iter().zip(tail) {
                        s += wv * xv;
                    }
                    *o = s;
                }
            }
            for (o, row) in ys.into_remainder().iter_mut().zip(rows.remainder().chunks_exact(k)) {
                *o = row.iter().zip(x).map(|(a, b)| a * b).sum();
            }
        },
    )
}

struct SendPtr(*mut f32);
// SAFETY: used only to hand disjoint output columns to parallel GEMM calls.
unsafe impl Sync for SendPtr {}
// SAFETY: the same: disjoint output columns only, each written by one thread.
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
