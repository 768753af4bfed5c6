//! Max and average pooling with Caffe's semantics.
//!
//! Output size: `ceil((in + 2*pad - k) / stride) + 1` (or floor for [`RoundMode::Floor`]); with
//! padding, a last window that would start inside the right/bottom padding is dropped. Each
//! window is clipped to the padded input; average pooling divides by the size of that clipped
//! window (padding included), then the window is clipped to the real input for reading.

use dejavu_net::shapes::{pool_geometry, pool_out};
use dejavu_net::{PoolMethod, PoolParams, Shape};

/// A pooling layer with its window resolved (global pooling becomes a full-input window).
#[derive(Clone, Debug)]
pub struct PoolKernel {
    pub method: PoolMethod,
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    pub ph: usize,
    pub pw: usize,
    pub input: Shape,
    pub output: Shape,
}

impl PoolKernel {
    /// Resolves `p` for `input` (global pooling, output size); the error says why the window
    /// does not fit.
    pub fn new(p: &PoolParams, input: Shape) -> Result<Self, String> {
        let g = pool_geometry(p, input);
        let oh = pool_out(input.h, g.kernel_h, g.stride_h, g.pad_h, g.round)?;
        let ow = pool_out(input.w, g.kernel_w, g.stride_w, g.pad_w, g.round)?;
        Ok(Self {
            method: p.method,
            kh: g.kernel_h,
            kw: g.kernel_w,
            sh: g.stride_h,
            sw: g.stride_w,
            ph: g.pad_h,
            pw: g.pad_w,
            input,
            output: Shape::new(input.c, oh, ow),
        })
    }

    /// Pools one channel plane `x` (`H x W`) into `y` (`OH x OW`): for each output row, the
    /// window's input rows are first reduced element-wise into one row (vectorisable), then each
    /// output takes its window's span of that row.
    pub fn run_plane(&self, x: &[f32], y: &mut [f32]) {
        ROW.with(|row| {
            let mut row = row.borrow_mut();
            if row.len() < self.input.w {
                row.resize(self.input.w, 0.0);
            }
            self.run_plane_with(x, y, &mut row[..self.input.w]);
        });
    }

    fn run_plane_with(&self, x: &[f32], y: &mut [f32], row: &mut [f32]) {
        let (h, w) = (self.input.h, self.input.w);
        let ow_n = self.output.w;
        for oh in 0..self.output.h {
            let hs = (oh * self.sh) as isize - self.ph as isize;
            let he = (hs + self.kh as isize).min((h + self.ph) as isize);
            let hs0 = hs.max(0) as usize;
            let he0 = (he.min(h as isize) as usize).max(hs0);
            let yr = &mut y[oh * ow_n..(oh + 1) * ow_n];
            match self.method {
                PoolMethod::Max => {
                    if he0 > hs0 {
                        row.copy_from_slice(&x[hs0 * w..hs0 * w + w]);
                        for r in hs0 + 1..he0 {
                            for (a, &b) in row.iter_mut().zip(&x[r * w..r * w + w]) {
                                *a = if b > *a { b } else { *a };
                            }
                        }
                    } else {
                        row.fill(f32::MIN);
                    }
                }
                PoolMethod::Ave => {
                    row.fill(0.0);
                    for r in hs0..he0 {
                        for (a, &b) in row.iter_mut().zip(&x[r * w..r * w + w]) {
                            *a += b;
                        }
                    }
                }
            }
            for (ow, out) in yr.iter_mut().enumerate() {
                let ws = (ow * self.sw) as isize - self.pw as isize;
                let we = (ws + self.kw as isize).min((w + self.pw) as isize);
                let ws0 = ws.max(0) as usize;
                let we0 = (we.min(w as isize) as usize).max(ws0);
                let span = &row[ws0..we0];
                *out = match self.method {
                    PoolMethod::Max => span.iter().fold(f32::MIN, |m, &v| if v > m { v } else { m }),
                    PoolMethod::Ave => {
                        let size = ((he - hs) * (we - ws)) as f32;
                        span.iter().sum::<f32>() / size
                    }
                };
            }
        }
    }
}

thread_local! {
    /// One input row of reductions per thread, grown once to the widest input seen.
    static ROW: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}
