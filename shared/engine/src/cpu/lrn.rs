//! Local response normalisation across channels, Caffe semantics:
//! `y_c = x_c / (k + alpha / n * sum_{c' in window(c)} x_c'^2) ^ beta`, the window of `n`
//! channels starting `(n - 1) / 2` before `c`, clipped to the existing channels.

use dejavu_net::{LrnParams, Shape};

/// A local response normalisation layer (across channels).
#[derive(Clone, Debug)]
pub struct LrnKernel {
    /// Window size, alpha, beta, k.
    pub p: LrnParams,
    /// Input (= output) shape of one image.
    pub shape: Shape,
}

impl LrnKernel {
    /// Scratch floats one image needs.
    pub fn scratch_len(&self) -> usize {
        self.shape.h * self.shape.w
    }

    /// Normalises one image `x` (`C x H x W`) into `y`; `scratch` holds `scratch_len()` floats.
    pub fn run(&self, x: &[f32], y: &mut [f32], scratch: &mut [f32]) {
        super::simd::simd(
            #[inline(always)]
            || self.run_impl(x, y, scratch),
        )
    }

    #[inline(always)]
    fn run_impl(&self, x: &[f32], y: &mut [f32], scratch: &mut [f32]) {
        let plane = self.shape.h * self.shape.w;
        let c = self.shape.c;
        let n = self.p.local_size;
        let pre = (n.saturating_sub(1) / 2) as isize;
        let post = n as isize - 1 - pre; // window of c covers [c - pre, c + post]
        let a = self.p.alpha / n as f32;
        let sum = &mut scratch[..plane];
        sum.fill(0.0);
        let sq_add = |sum: &mut [f32], ch: isize, sign: f32| {
            if ch >= 0 && (ch as usize) < c {
                let xs = &x[ch as usize * plane..(ch as usize + 1) * plane];
                for (s, &v) in sum.iter_mut().zip(xs) {
                    *s += sign * v * v;
                }
            }
        };
        for ch in 0..post {
            sq_add(sum, ch, 1.0);
        }
        let beta = self.p.beta;
        for ch in 0..c as isize {
            sq_add(sum, ch + post, 1.0);
            if ch - pre > 0 {
                sq_add(sum, ch - pre - 1, -1.0);
            }
            let xs = &x[ch as usize * plane..(ch as usize + 1) * plane];
            let ys = &mut y[ch as usize * plane..(ch as usize + 1) * plane];
            if beta == 0.75 {
                for ((o, &v), &s) in ys.iter_mut().zip(xs).zip(sum.iter()) {
                    let d = self.p.k + a * s.max(0.0);
                    let r = d.sqrt();
                    *o = v / (r * r.sqrt());
                }
            } else {
                for ((o, &v), &s) in ys.iter_mut().zip(xs).zip(sum.iter()) {
                    *o = v * (self.p.k + a * s.max(0.0)).powf(-beta);
                }
            }
        }
    }
}
