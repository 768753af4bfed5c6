//! Pillow-compatible resampling of 8-bit RGB images with the bilinear ("triangle") filter:
//! a port of Pillow's `ImagingResample` (libImaging/Resample.c) so that our network inputs
//! match a Python/Pillow pipeline value for value.
//!
//! Per axis, output pixel `i` has centre `c = (i + 0.5) * scale` in input coordinates, with
//! `scale = in / out`. When shrinking, the filter is stretched by `scale` (antialiasing: each
//! output averages every input pixel under its footprint); when enlarging it is the plain
//! 2-tap triangle. Weights `w(x) = max(0, 1 - |x - c + 0.5| / s)` over input pixels
//! `floor(c - support + 0.5) .. floor(c + support + 0.5)` (clipped to the image), `s =
//! max(scale, 1)`, `support = s`, are normalised to sum 1 in f64, then turned into 22-bit
//! fixed point (rounded half away from zero). Each pass accumulates in integers starting from
//! half a unit, shifts back and clamps to 0..255: the horizontal pass first, rounded to u8, then
//! the vertical pass, as Pillow does for 8-bit images (Pillow 13 goes vertical first when the
//! height shrinks much more than the width: [`vertical_first`]). An axis whose size does not
//! change is left alone.

/// Fixed-point precision of the 8-bit path (Pillow's `PRECISION_BITS = 32 - 8 - 2`).
const PRECISION_BITS: u32 = 22;

/// Coefficients of one axis: for each output pixel the first input index, the tap count, and
/// `ksize` fixed-point weights (the unused tail is zero).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AxisCoeffs {
    /// Input pixels along the axis.
    pub in_size: usize,
    /// Output pixels along the axis.
    pub out_size: usize,
    /// Weights stored per output pixel.
    pub ksize: usize,
    /// Per output pixel: (first input pixel, taps).
    pub bounds: Vec<(usize, usize)>,
    /// `out_size x ksize` fixed-point weights, row-major.
    pub weights: Vec<i32>,
}

impl AxisCoeffs {
    /// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc` for the bilinear filter.
    pub fn bilinear(in_size: usize, out_size: usize) -> Self {
        let support_base = 1.0f64;
        let scale = in_size as f64 / out_size.max(1) as f64;
        let filterscale = scale.max(1.0);
        let support = support_base * filterscale;
        let ksize = support.ceil() as usize * 2 + 1;
        let mut bounds = Vec::with_capacity(out_size);
        let mut weights = vec![0i32; out_size * ksize];
        let mut k = vec![0f64; ksize];
        let ss = 1.0 / filterscale;
        for (xx, row) in weights.chunks_exact_mut(ksize).enumerate() {
            let center = (xx as f64 + 0.5) * scale;
            // C's (int) truncates toward zero; the max with 0 makes that a floor here
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let n = xmax.saturating_sub(xmin).min(ksize);
            let mut ww = 0.0;
            for (x, kx) in k.iter_mut().enumerate().take(n) {
                let t = ((x + xmin) as f64 - center + 0.5) * ss;
                let w = triangle(t);
                *kx = w;
                ww += w;
            }
            for (x, out) in row.iter_mut().enumerate().take(n) {
                let w = if ww != 0.0 { k[x] / ww } else { k[x] };
                let f = w * f64::from(1u32 << PRECISION_BITS);
                *out = if f < 0.0 { (f - 0.5) as i32 } else { (f + 0.5) as i32 };
            }
            bounds.push((xmin, n));
        }
        AxisCoeffs { in_size, out_size, ksize, bounds, weights }
    }
}

/// Pillow 13 (python-pillow/Pillow#9549) runs the vertical pass first when the height shrinks
/// by more than twice as many pixels as the width does; earlier Pillows always went horizontal
/// first. Because the first pass is rounded to u8, the order shows in the last bit; we follow
/// Pillow 13 (checked against it on 739 random size pairs).
pub fn vertical_first(sw: usize, sh: usize, dw: usize, dh: usize) -> bool {
    dh < sh && (sh - dh) as i64 > 2 * (sw as i64 - dw as i64)
}

fn triangle(x: f64) -> f64 {
    let x = x.abs();
    if x < 1.0 { 1.0 - x } else { 0.0 }
}

#[inline]
fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Reusable resampler: coefficients are computed once per (input size, output size) and the
/// intermediate buffer is kept, so resizing a stream of same-size frames allocates nothing.
#[derive(Clone, Debug, Default)]
pub struct Resampler {
    horiz: AxisCoeffs,
    vert: AxisCoeffs,
    tmp: Vec<u8>,
}

impl Resampler {
    /// A resampler with no coefficients yet (made on the first resize).
    pub fn new() -> Self {
        Self::default()
    }

    /// Resize packed RGB `src` (`sw x sh`) into `dst` (`dw x dh`, `dw * dh * 3` bytes).
    /// Sizes must be positive and the slices of the stated lengths (checked by the caller).
    pub fn resize(
        &mut self,
        src: &[u8],
        sw: usize,
        sh: usize,
        dst: &mut [u8],
        dw: usize,
        dh: usize,
    ) {
        if self.horiz.in_size != sw || self.horiz.out_size != dw {
            self.horiz = AxisCoeffs::bilinear(sw, dw);
        }
        if self.vert.in_size != sh || self.vert.out_size != dh {
            self.vert = AxisCoeffs::bilinear(sh, dh);
        }
        match (sw != dw, sh != dh) {
            (false, false) => dst.copy_from_slice(src),
            (true, false) => horizontal(src, sw, sh, dst, dw, &self.horiz),
            (false, true) => vertical(src, sw, dst, dh, &self.vert),
            (true, true) if vertical_first(sw, sh, dw, dh) => {
                self.tmp.resize(sw * dh * 3, 0);
                vertical(src, sw, &mut self.tmp, dh, &self.vert);
                horizontal(&self.tmp, sw, dh, dst, dw, &self.horiz);
            }
            (true, true) => {
                self.tmp.resize(dw * sh * 3, 0);
                horizontal(src, sw, sh, &mut self.tmp, dw, &self.horiz);
                vertical(&self.tmp, dw, dst, dh, &self.vert);
            }
        }
    }
}

/// Rows resampled together by [`horizontal`]: one 16-lane vector of i32 accumulators.
const ROWS: usize = 16;

/// The horizontal pass. Each output pixel is a short dot product over neighbouring input
/// pixels, which does not vectorise along a row; so blocks of [`ROWS`] rows are transposed to
/// column-major (`cols[x * 3 + channel][row]`) and the same weights are applied to all rows of
/// the block at once, one vector lane per row. Integer sums: the result is the scalar one exactly.
fn horizontal(src: &[u8], sw: usize, sh: usize, dst: &mut [u8], dw: usize, c: &AxisCoeffs) {
    #[cfg(target_arch = "x86_64")]
    if dejavu_simd::features().avx2 {
        // SAFETY: the CPU supports AVX2, checked just above.
        return unsafe { horizontal_avx2(src, sw, sh, dst, dw, c) };
    }
    horizontal_generic(src, sw, sh, dst, dw, c);
}

/// [`horizontal_generic`] compiled for AVX2 (8-bit widening and 32-bit multiplies in vectors;
/// the x86-64 baseline has neither, and the loops then stay scalar).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn horizontal_avx2(
    src: &[u8],
    sw: usize,
    sh: usize,
    dst: &mut [u8],
    dw: usize,
    c: &AxisCoeffs,
) {
    horizontal_generic(src, sw, sh, dst, dw, c);
}

#[inline(always)]
fn horizontal_generic(src: &[u8], sw: usize, sh: usize, dst: &mut [u8], dw: usize, c: &AxisCoeffs) {
    let half = 1i32 << (PRECISION_BITS - 1);
    let (sstride, dstride) = (sw * 3, dw * 3);
    let mut cols = vec![[0u8; ROWS]; sstride];
    // `src` holds sh rows of sw pixels, `dst` the same rows of dw pixels (the callers' sizes).
    let src = &src[..sh * sstride];
    for (sblock, dblock) in src.chunks(ROWS * sstride).zip(dst.chunks_mut(ROWS * dstride)) {
        // Transposed in tiles of 256 columns (4 KiB of `cols`), so that the 16 strided passes
        // stay in L1 whatever the frame width.
        for t0 in (0..sstride).step_by(256) {
            let t1 = (t0 + 256).min(sstride);
            let tile = &mut cols[t0..t1];
            // A block has at most ROWS rows, so `r` indexes a column of `cols`.
            for (r, srow) in sblock.chunks_exact(sstride).enumerate() {
                for (col, &v) in tile.iter_mut().zip(&srow[t0..t1]) {
                    col[r] = v;
                }
            }
        }
        for (xx, (&(xmin, n), k)) in
            c.bounds.iter().zip(c.weights.chunks_exact(c.ksize)).enumerate()
        {
            let mut acc = [[half; ROWS]; 3];
            // The taps of an output pixel lie inside the input row (`AxisCoeffs::bilinear`).
            let taps = &cols[xmin * 3..(xmin + n) * 3];
            for (px, &w) in taps.chunks_exact(3).zip(k) {
                for (a, col) in acc.iter_mut().zip(px) {
                    for (x, &v) in a.iter_mut().zip(col) {
                        *x += i32::from(v) * w;
                    }
                }
            }
            // Shift and clamp in vectors, then one 3-byte store per row.
            let px: [[u8; ROWS]; 3] = acc.map(|a| a.map(clip8));
            for (r, drow) in dblock.chunks_exact_mut(dstride).enumerate() {
                drow[xx * 3..xx * 3 + 3].copy_from_slice(&[px[0][r], px[1][r], px[2][r]]);
            }
        }
    }
}

/// The vertical pass: each output row is a weighted sum of whole input rows, accumulated row by
/// row over the full width (vectorises).
fn vertical(src: &[u8], w: usize, dst: &mut [u8], dh: usize, c: &AxisCoeffs) {
    #[cfg(target_arch = "x86_64")]
    if dejavu_simd::features().avx2 {
        // SAFETY: the CPU supports AVX2, checked just above.
        return unsafe { vertical_avx2(src, w, dst, dh, c) };
    }
    vertical_generic(src, w, dst, dh, c);
}

/// [`vertical_generic`] compiled for AVX2, as [`horizontal_avx2`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn vertical_avx2(src: &[u8], w: usize, dst: &mut [u8], dh: usize, c: &AxisCoeffs) {
    vertical_generic(src, w, dst, dh, c);
}

#[inline(always)]
fn vertical_generic(src: &[u8], w: usize, dst: &mut [u8], dh: usize, c: &AxisCoeffs) {
    let half = 1i32 << (PRECISION_BITS - 1);
    let stride = w * 3;
    let mut acc = vec![0i32; stride];
    for (yy, drow) in dst.chunks_exact_mut(stride).enumerate().take(dh) {
        // One bound and `ksize` weights per output row, whose taps lie inside the input
        // (`AxisCoeffs::bilinear`).
        let (ymin, n) = c.bounds[yy];
        let k = &c.weights[yy * c.ksize..(yy + 1) * c.ksize];
        acc.fill(half);
        for (j, &wt) in k.iter().enumerate().take(n) {
            let srow = &src[(ymin + j) * stride..(ymin + j + 1) * stride];
            for (a, &v) in acc.iter_mut().zip(srow) {
                *a += i32::from(v) * wt;
            }
        }
        for (o, &a) in drow.iter_mut().zip(&acc) {
            *o = clip8(a);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_and_identity_is_exact() {
        for (i, o) in [(480, 227), (227, 480), (13, 13), (1000, 7), (5, 1)] {
            let c = AxisCoeffs::bilinear(i, o);
            for row in c.weights.chunks_exact(c.ksize) {
                let s: i64 = row.iter().map(|&w| i64::from(w)).sum();
                assert!((s - (1 << PRECISION_BITS)).abs() <= c.ksize as i64, "{i}->{o}: {s}");
            }
        }
        let src: Vec<u8> = (0..4 * 3 * 3).map(|v| (v * 7 % 256) as u8).collect();
        let mut dst = vec![0; src.len()];
        Resampler::new().resize(&src, 4, 3, &mut dst, 4, 3);
        assert_eq!(src, dst);
    }

    /// The passes written plainly, one output value at a time (the form Pillow's C code has).
    fn reference(src: &[u8], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<u8> {
        let (hc, vc) = (AxisCoeffs::bilinear(sw, dw), AxisCoeffs::bilinear(sh, dh));
        let half = 1i32 << (PRECISION_BITS - 1);
        let tap = |c: &AxisCoeffs, o: usize, get: &dyn Fn(usize) -> u8| {
            let (min, n) = c.bounds[o];
            let k = &c.weights[o * c.ksize..];
            clip8((0..n).fold(half, |acc, j| acc + i32::from(get(min + j)) * k[j]))
        };
        let horiz = |img: &[u8], w: usize, h: usize| -> Vec<u8> {
            (0..h * dw * 3)
                .map(|i| tap(&hc, i / 3 % dw, &|x| img[(i / 3 / dw * w + x) * 3 + i % 3]))
                .collect()
        };
        let vert = |img: &[u8], w: usize| -> Vec<u8> {
            (0..dh * w * 3)
                .map(|i| tap(&vc, i / (w * 3), &|y| img[y * w * 3 + i % (w * 3)]))
                .collect()
        };
        if vertical_first(sw, sh, dw, dh) {
            horiz(&vert(src, sw), sw, dh)
        } else {
            vert(&horiz(src, sw, sh), dw)
        }
    }

    #[test]
    fn vectorised_passes_equal_the_plain_ones_on_camera_sizes() {
        for (sw, sh, dw, dh) in
            [(640, 480, 227, 227), (1280, 720, 224, 224), (300, 17, 20, 40), (33, 500, 227, 227)]
        {
            let src: Vec<u8> = (0..sw * sh * 3)
                .map(|i: usize| (i.wrapping_mul(2_654_435_761) >> 11) as u8)
                .collect();
            let mut dst = vec![0; dw * dh * 3];
            Resampler::new().resize(&src, sw, sh, &mut dst, dw, dh);
            assert!(dst == reference(&src, sw, sh, dw, dh), "{sw}x{sh} -> {dw}x{dh}");
        }
    }

    #[test]
    fn constant_image_stays_constant() {
        let src = vec![200u8; 37 * 23 * 3];
        let mut dst = vec![0; 11 * 50 * 3];
        Resampler::new().resize(&src, 37, 23, &mut dst, 11, 50);
        assert!(dst.iter().all(|&v| v == 200));
    }
}
