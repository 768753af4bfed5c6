//! Dense SIFT on a regular grid at several scales (VLFeat `vl_phow` / `vl_dsift` style, the
//! settings of Chatfield et al. 2011).
//!
//! Per scale (bin size `b` pixels), computed once for the whole image and then sampled:
//!
//! 1. the grey image is smoothed with a Gaussian of `sigma = sqrt((b / magnif)^2 - 0.25)`;
//! 2. gradients by central differences; each pixel's magnitude is split between the two nearest of
//!    8 orientation bins (linear interpolation in angle) -> 8 orientation maps;
//! 3. each map is filtered with the separable triangle kernel `1 - |d| / b` (spatial bilinear
//!    binning), built as two running box sums of width `b`, so the cost does not depend on `b`;
//! 4. a descriptor at a grid point reads the 4 x 4 cells x 8 orientations = 128 filtered values at
//!    the cell centres, weighted by a Gaussian window (sigma = `window_sigma` bins, constant per
//!    cell as VLFeat's fast mode), L2-normalised, clipped at 0.2 and renormalised.
//!
//! Descriptor layout: `index = (cell_y * 4 + cell_x) * 8 + orientation`, orientation `o` covering
//! angles around `o * 45` degrees (x right, y down). Descriptors whose norm before normalisation is
//! below `contrast_threshold` (flat regions) are dropped.

use rayon::prelude::*;

use crate::{GreyImage, HandcraftedError};

/// Length of one SIFT descriptor.
pub const SIFT_DIM: usize = 128;
const ORIENTATIONS: usize = 8;
const CELLS: usize = 4;

/// Dense-SIFT settings. They are stored in every [`crate::Vocabulary`] so that encoding uses the
/// settings the vocabulary was trained with.
#[derive(Debug, Clone, PartialEq)]
pub struct SiftParams {
    /// The grey image is first resized (aspect kept) so that its longer side is this many pixels.
    pub max_side: usize,
    /// Grid step between descriptor centres, pixels (shared by all scales).
    pub step: usize,
    /// Spatial bin sizes in pixels, one scale each (a descriptor spans 4 bins).
    pub bin_sizes: Vec<usize>,
    /// Smoothing: sigma = sqrt((bin / magnif)^2 - 0.25).
    pub magnif: f32,
    /// Descriptors whose raw norm is below this are dropped (flat regions).
    pub contrast_threshold: f32,
    /// Gaussian window over the 4x4 cells, standard deviation in bins.
    pub window_sigma: f32,
}

impl Default for SiftParams {
    fn default() -> Self {
        SiftParams {
            max_side: 320,
            step: 4,
            bin_sizes: vec![4, 6, 8, 10],
            magnif: 6.0,
            contrast_threshold: 0.005,
            window_sigma: 2.0,
        }
    }
}

/// A dense-SIFT extractor.
#[derive(Debug, Clone)]
pub struct DenseSift {
    params: SiftParams,
}

impl DenseSift {
    /// An extractor with `params`.
    pub fn new(params: SiftParams) -> Self {
        DenseSift { params }
    }

    /// The settings.
    pub fn params(&self) -> &SiftParams {
        &self.params
    }

    /// Descriptors of an RGB image: grey, resized to `max_side`, then [`describe`](Self::describe).
    pub fn describe_rgb(&self, img: &image::RgbImage) -> Result<Vec<f32>, HandcraftedError> {
        let grey = GreyImage::from_rgb(img)?.resize_longer_side(self.params.max_side);
        self.describe(&grey)
    }

    /// All descriptors of `grey` at its own resolution, concatenated (`n * 128` values, every
    /// descriptor unit-norm). Errors if the image is too small for the largest scale.
    pub fn describe(&self, grey: &GreyImage) -> Result<Vec<f32>, HandcraftedError> {
        let (w, h) = (grey.width(), grey.height());
        let bmax = self.params.bin_sizes.iter().copied().max().unwrap_or(0);
        let bad = |reason: String| HandcraftedError::BadImage {
            width: w as u32,
            height: h as u32,
            reason,
        };
        if bmax == 0 || self.params.bin_sizes.contains(&0) || self.params.step == 0 {
            return Err(bad(format!("invalid dense-SIFT settings {:?}", self.params)));
        }
        // Descriptor centres (cx, cy) shared by all scales; a scale-b descriptor's first cell
        // centre is at c - 1.5 b and its support reaches c +- 2.5 b - 1.
        let lo = (5 * bmax).div_ceil(2) - 1;
        if w < 2 * lo + 2 || h < 2 * lo + 2 {
            return Err(bad(format!(
                "too small for dense SIFT with {bmax}-pixel bins (needs at least {0}x{0})",
                2 * lo + 2
            )));
        }
        let xs: Vec<usize> = (lo..w - lo - 1).step_by(self.params.step).collect();
        let ys: Vec<usize> = (lo..h - lo - 1).step_by(self.params.step).collect();
        let per_scale: Vec<Vec<f32>> = self
            .params
            .bin_sizes
            .par_iter()
            .map(|&b| self.describe_scale(grey, b, &xs, &ys))
            .collect();
        Ok(per_scale.concat())
    }

    fn describe_scale(&self, grey: &GreyImage, b: usize, xs: &[usize], ys: &[usize]) -> Vec<f32> {
        let (w, h) = (grey.width(), grey.height());
        let sigma = ((b as f32 / self.params.magnif).powi(2) - 0.25).max(0.0).sqrt();
        let smooth = gaussian_blur(grey.data(), w, h, sigma);
        let mut maps = orientation_maps(&smooth, w, h);
        triangle_filter(&mut maps, w, h, b);
        let norm = 1.0 / (b * b) as f32; // triangle filter weights b - |d| per axis
        let half = (CELLS as f32 - 1.0) / 2.0;
        let win: Vec<f32> = (0..CELLS)
            .map(|i| {
                let u = (i as f32 - half) / self.params.window_sigma;
                (-0.5 * u * u).exp() * norm.sqrt()
            })
            .collect();
        let off = (3 * b) / 2; // centre - first cell centre
        let mut out = Vec::with_capacity(xs.len() * ys.len() * SIFT_DIM);
        let mut d = [0.0f32; SIFT_DIM];
        for &cy in ys {
            for &cx in xs {
                let (x0, y0) = (cx - off, cy - off);
                for (j, wy) in win.iter().enumerate() {
                    let row = (y0 + j * b) * w;
                    for (i, wx) in win.iter().enumerate() {
                        let p = (row + x0 + i * b) * ORIENTATIONS;
                        let cell = (j * CELLS + i) * ORIENTATIONS;
                        let ww = wx * wy;
                        for (dv, m) in
                            d[cell..cell + ORIENTATIONS].iter_mut().zip(&maps[p..p + ORIENTATIONS])
                        {
                            *dv = m * ww;
                        }
                    }
                }
                if normalise_sift(&mut d, self.params.contrast_threshold) {
                    out.extend_from_slice(&d);
                }
            }
        }
        out
    }
}

/// SIFT normalisation in place: L2, clip at 0.2, L2 again. Returns false (descriptor to drop) if
/// the raw norm is below `threshold`.
pub fn normalise_sift(d: &mut [f32], threshold: f32) -> bool {
    let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
    if n.is_nan() || n < threshold || n == 0.0 {
        return false;
    }
    d.iter_mut().for_each(|v| *v = (*v / n).min(0.2));
    let n2 = d.iter().map(|v| v * v).sum::<f32>().sqrt();
    if n2 > 0.0 {
        d.iter_mut().for_each(|v| *v /= n2);
    }
    true
}

/// The 8 orientation maps, interleaved (`[(y * w + x) * 8 + o]`): gradient magnitude split
/// linearly between the two nearest bins.
fn orientation_maps(img: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut maps = vec![0.0f32; w * h * ORIENTATIONS];
    for y in 0..h {
        let up = y.saturating_sub(1);
        let down = (y + 1).min(h - 1);
        for x in 0..w {
            let left = x.saturating_sub(1);
            let right = (x + 1).min(w - 1);
            let gx = (img[y * w + right] - img[y * w + left]) * 0.5;
            let gy = (img[down * w + x] - img[up * w + x]) * 0.5;
            let m = (gx * gx + gy * gy).sqrt();
            if m == 0.0 {
                continue;
            }
            let t = angle_in_bins(gx, gy);
            let f = t.floor();
            let frac = t - f;
            let b0 = (f as usize) % ORIENTATIONS;
            let b1 = (b0 + 1) % ORIENTATIONS;
            let px = (y * w + x) * ORIENTATIONS;
            maps[px + b0] += m * (1.0 - frac);
            maps[px + b1] += m * frac;
        }
    }
    maps
}

/// The gradient's angle in units of 45 degrees, in `[0, 8]` (8 only for angle 0 approached from
/// below, which `% 8` maps back to bin 0). Octant by comparisons, then a polynomial arctangent on
/// `[0, 1]` (max error about 1e-5 rad); exact on the axes and diagonals.
fn angle_in_bins(gx: f32, gy: f32) -> f32 {
    let (ax, ay) = (gx.abs(), gy.abs());
    let to_bins = 4.0 / std::f32::consts::PI;
    let q = if ay <= ax { atan01(ay / ax) * to_bins } else { 2.0 - atan01(ax / ay) * to_bins };
    match (gx >= 0.0, gy >= 0.0) {
        (true, true) => q,
        (false, true) => 4.0 - q,
        (false, false) => 4.0 + q,
        (true, false) => 8.0 - q,
    }
}

/// arctan on `[0, 1]`: odd minimax polynomial of degree 11 (Abramowitz & Stegun 4.4.49 family).
fn atan01(r: f32) -> f32 {
    let r2 = r * r;
    r * (0.999_977_26
        + r2 * (-0.332_623_47
            + r2 * (0.193_543_46 + r2 * (-0.116_432_87 + r2 * (0.052_653_32 + r2 * -0.011_721_2)))))
}

/// Separable Gaussian blur, edges clamped. `sigma <= 0.05` returns a copy.
fn gaussian_blur(img: &[f32], w: usize, h: usize, sigma: f32) -> Vec<f32> {
    if sigma <= 0.05 {
        return img.to_vec();
    }
    let r = (3.0 * sigma).ceil() as usize;
    let mut k: Vec<f32> =
        (0..=2 * r).map(|i| (-0.5 * ((i as f32 - r as f32) / sigma).powi(2)).exp()).collect();
    let s: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    // Horizontal: each row copied into an edge-clamped padded line, then a plain dot per pixel.
    let mut tmp = vec![0.0f32; w * h];
    let mut line = vec![0.0f32; w + 2 * r];
    for (src, dst) in img.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
        let (first, last) = (src[0], src[w - 1]);
        line[..r].fill(first);
        line[r..r + w].copy_from_slice(src);
        line[r + w..].fill(last);
        for (x, o) in dst.iter_mut().enumerate() {
            *o = k.iter().zip(&line[x..x + 2 * r + 1]).map(|(a, b)| a * b).sum();
        }
    }
    // Vertical: whole rows at a time.
    let mut out = vec![0.0f32; w * h];
    for (i, kv) in k.iter().enumerate() {
        for y in 0..h {
            let sy = (y + i).saturating_sub(r).min(h - 1);
            let src = &tmp[sy * w..(sy + 1) * w];
            let dst = &mut out[y * w..(y + 1) * w];
            for (o, v) in dst.iter_mut().zip(src) {
                *o += kv * v;
            }
        }
    }
    out
}

/// In place: separable triangle filter with weights `b - |d|`, `|d| < b`, zero outside the image,
/// on `c`-channel interleaved rows (`[(y * w + x) * c + ch]`). Each axis is a causal then an
/// anti-causal running box sum of width `b`; the vertical pass works on whole rows.
fn triangle_filter(m: &mut [f32], w: usize, h: usize, b: usize) {
    let c = m.len() / (w * h);
    // Horizontal: each row is w "pixels" of c channels.
    let mut tmp = Vec::new();
    for row in m.chunks_exact_mut(w * c) {
        box_pair(row, &mut tmp, w, c, b);
    }
    // Vertical: "pixels" are whole rows of w * c values.
    box_pair(m, &mut tmp, h, w * c, b);
}

/// `line` (n items of `c` values) <- anticausal_box(causal_box(line)), both of width `b`, zero
/// outside. `tmp` is scratch.
fn box_pair(line: &mut [f32], tmp: &mut Vec<f32>, n: usize, c: usize, b: usize) {
    let ext = n + b - 1; // the causal sums reach b - 1 items past the end
    tmp.clear();
    tmp.resize(ext * c, 0.0);
    let mut acc = vec![0.0f32; c];
    for i in 0..ext {
        if i < n {
            for (a, v) in acc.iter_mut().zip(&line[i * c..(i + 1) * c]) {
                *a += v;
            }
        }
        if i >= b && i - b < n {
            for (a, v) in acc.iter_mut().zip(&line[(i - b) * c..(i - b + 1) * c]) {
                *a -= v;
            }
        }
        tmp[i * c..(i + 1) * c].copy_from_slice(&acc);
    }
    acc.iter_mut().for_each(|a| *a = 0.0);
    for i in (0..ext).rev() {
        for (a, v) in acc.iter_mut().zip(&tmp[i * c..(i + 1) * c]) {
            *a += v;
        }
        if i + b < ext {
            for (a, v) in acc.iter_mut().zip(&tmp[(i + b) * c..(i + b + 1) * c]) {
                *a -= v;
            }
        }
        if i < n {
            // Running sums of non-negative values: clamp the rounding residue at zero.
            for (o, a) in line[i * c..(i + 1) * c].iter_mut().zip(&acc) {
                *o = a.max(0.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn orientation_energy(descs: &[f32]) -> [f32; ORIENTATIONS] {
        let mut e = [0.0f32; ORIENTATIONS];
        for (i, v) in descs.iter().enumerate() {
            e[i % ORIENTATIONS] += v;
        }
        e
    }

    #[test]
    fn horizontal_ramp_puts_all_energy_in_bin_zero() {
        let g = GreyImage::from_fn(120, 100, |x, _| x as f32 / 120.0);
        let s = DenseSift::new(SiftParams { step: 8, ..SiftParams::default() });
        let d = s.describe(&g).expect("big enough");
        assert!(!d.is_empty() && d.len().is_multiple_of(SIFT_DIM));
        let e = orientation_energy(&d);
        assert!(e[0] > 0.0);
        assert!(e[1..].iter().all(|v| *v == 0.0), "{e:?}");
    }

    #[test]
    fn vertical_ramp_and_diagonal_go_to_their_bins() {
        // Brightness increasing downwards: gradient along +y = 90 degrees = bin 2.
        let g = GreyImage::from_fn(100, 100, |_, y| y as f32 / 100.0);
        let d = DenseSift::new(SiftParams::default()).describe(&g).expect("ok");
        let e = orientation_energy(&d);
        assert!(e[2] > 0.0 && e.iter().enumerate().all(|(i, v)| i == 2 || *v == 0.0), "{e:?}");
        // A ramp whose gradient points at 22.5 degrees splits evenly between bins 0 and 1.
        let a = 22.5f32.to_radians();
        let g =
            GreyImage::from_fn(100, 100, |x, y| (x as f32 * a.cos() + y as f32 * a.sin()) / 200.0);
        let e =
            orientation_energy(&DenseSift::new(SiftParams::default()).describe(&g).expect("ok"));
        assert!((e[0] - e[1]).abs() < 1e-3 * e[0], "{e:?}");
        assert!(e[2..].iter().all(|v| *v < 1e-3 * e[0]), "{e:?}");
    }

    #[test]
    fn normalisation_clips_and_renormalises() {
        // One dominant value: after L2 it is 1, clipped to 0.2, renormalised with the rest.
        let mut d = [0.0f32; SIFT_DIM];
        d[0] = 10.0;
        d[1] = 1.0;
        assert!(normalise_sift(&mut d, 0.005));
        let n: f32 = d.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-5);
        // raw/|raw| = (0.995, 0.0995) -> clip (0.2, 0.0995) -> renormalise.
        let r = (0.2f32.powi(2) + 0.0995f32.powi(2)).sqrt();
        assert!((d[0] - 0.2 / r).abs() < 1e-3, "{}", d[0]);
        assert!((d[1] - 0.0995 / r).abs() < 1e-3, "{}", d[1]);
        // Flat: dropped.
        let mut z = [0.001f32 / 128.0; SIFT_DIM];
        assert!(!normalise_sift(&mut z, 0.005));
        let mut nan = [f32::NAN; SIFT_DIM];
        assert!(!normalise_sift(&mut nan, 0.005));
    }

    #[test]
    fn checkerboard_descriptors_are_unit_and_non_negative() {
        let g = GreyImage::from_fn(96, 96, |x, y| ((x / 7 + y / 5) % 2) as f32);
        let d = DenseSift::new(SiftParams::default()).describe(&g).expect("ok");
        for chunk in d.chunks(SIFT_DIM) {
            let n: f32 = chunk.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((n - 1.0).abs() < 1e-4);
            assert!(chunk.iter().all(|v| (0.0..=1.0).contains(v)));
        }
    }

    #[test]
    fn triangle_filter_matches_direct_sum() {
        let (w, h, b) = (17usize, 5usize, 4usize);
        let src: Vec<f32> = (0..w * h).map(|i| ((i * 37) % 11) as f32).collect();
        let mut m = src.clone();
        triangle_filter(&mut m, w, h, b);
        // Same through the 8-channel interleaved path (channel 3 carries the data).
        let mut inter = vec![0.0f32; w * h * 8];
        for (i, v) in src.iter().enumerate() {
            inter[i * 8 + 3] = *v;
        }
        triangle_filter(&mut inter, w, h, b);
        for y in 0..h {
            for x in 0..w {
                let mut s = 0.0;
                for yy in 0..h {
                    for xx in 0..w {
                        let dx = (xx as isize - x as isize).unsigned_abs();
                        let dy = (yy as isize - y as isize).unsigned_abs();
                        if dx < b && dy < b {
                            s += src[yy * w + xx] * ((b - dx) * (b - dy)) as f32;
                        }
                    }
                }
                assert!((m[y * w + x] - s).abs() < 1e-3, "({x},{y}) {} vs {s}", m[y * w + x]);
                assert!((inter[(y * w + x) * 8 + 3] - s).abs() < 1e-3);
                assert_eq!(inter[(y * w + x) * 8 + 2], 0.0);
            }
        }
    }

    #[test]
    fn fast_angle_matches_atan2() {
        for i in 0..3600 {
            let a = (i as f32 / 10.0).to_radians();
            let (gx, gy) = (a.cos() * 0.3, a.sin() * 0.3);
            let mut want = gy.atan2(gx) / (std::f32::consts::PI / 4.0);
            if want < 0.0 {
                want += 8.0;
            }
            let got = angle_in_bins(gx, gy);
            let d = (got - want).abs();
            let diff = d.min(8.0 - d);
            assert!(diff < 1e-4, "angle {a}: {got} vs {want}");
        }
        assert_eq!(angle_in_bins(1.0, 0.0), 0.0);
        assert_eq!(angle_in_bins(0.0, 1.0), 2.0);
        assert_eq!(angle_in_bins(-1.0, 0.0), 4.0);
        assert_eq!(angle_in_bins(0.0, -1.0), 6.0);
        assert!((angle_in_bins(1.0, 1.0) - 1.0).abs() < 1e-4);
    }

    #[test]
    fn too_small_image_is_an_error() {
        let g = GreyImage::from_fn(30, 30, |_, _| 0.0);
        assert!(DenseSift::new(SiftParams::default()).describe(&g).is_err());
    }
}
