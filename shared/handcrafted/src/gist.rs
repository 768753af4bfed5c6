//! GIST (Oliva & Torralba 2001), following the reference MATLAB code `LMgist.m` (Torralba):
//!
//! 1. grey, resized so the shorter side is `image_size` and centre-cropped to a square
//!    (`imresizecrop`), then stretched to `[0, 255]`;
//! 2. prefilter (`prefilt.m`, `fc = 4`): `log(1 + I)`, symmetric padding, whitening by subtracting
//!    the Gaussian low-pass `exp(-(fx^2 + fy^2) / s1^2)`, `s1 = fc / sqrt(ln 2)`, then local contrast
//!    normalisation `I / (0.2 + sqrt(|lowpass(I^2)|))`;
//! 3. symmetric padding by `boundary` pixels and one forward FFT; for each of the 4 scales x 8
//!    orientations the transfer function (`createGabor.m`)
//!    `exp(-10 * 0.35 * (fr / n / f0 - 1)^2 - 2 * pi * (16 or^2 / 32^2) * tr^2)`,
//!    `f0 = 0.3 / 1.85^scale`, `tr` = angle + `pi * o / or` wrapped to `[-pi, pi]`, is applied and
//!    the magnitude of the inverse FFT is averaged on a 4 x 4 grid of the unpadded image;
//! 4. the 512 values (filter-major, scale-major within, then grid cells column-major as MATLAB)
//!    are L2-normalised (the reference returns them raw).
//!
//! FFT plans are made once per [`Gist`]. The inverse FFT's first pass skips the spectrum rows
//! where a filter's transfer function is below `1e-6` everywhere (set to zero), which removes a
//! good part of the work for the coarse scales. The prefilter's FFT size is the padded size
//! rounded up to a 2-3-5-smooth even number (266 -> 270 for 256 images); the extra padding is
//! symmetric and cropped away again.

use std::sync::Arc;

use rayon::prelude::*;
use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};

use crate::linalg::l2_normalise;
use crate::{GreyImage, HandcraftedError};

const PREFILT_PAD: usize = 5;
const ZERO: f32 = 1e-6;

/// GIST settings (defaults = `LMgist`'s: 256 pixels, 4 blocks, 8 orientations at 4 scales,
/// `fc_prefilt` 4, boundary extension 32).
#[derive(Debug, Clone, PartialEq)]
pub struct GistParams {
    /// Side of the square working image.
    pub image_size: usize,
    /// Orientations at each scale (its length is the number of scales).
    pub orientations_per_scale: Vec<usize>,
    /// Grid cells per side over which filter energies are averaged.
    pub number_blocks: usize,
    /// Cut-off of the prefilter's Gaussian (in FFT bins).
    pub fc_prefilt: f32,
    /// Symmetric padding before the Gabor FFT.
    pub boundary_extension: usize,
}

impl Default for GistParams {
    fn default() -> Self {
        GistParams {
            image_size: 256,
            orientations_per_scale: vec![8; 4],
            number_blocks: 4,
            fc_prefilt: 4.0,
            boundary_extension: 32,
        }
    }
}

impl GistParams {
    /// Length of the descriptor: filters x blocks^2 (512 by default).
    pub fn dim(&self) -> usize {
        self.orientations_per_scale.iter().sum::<usize>() * self.number_blocks * self.number_blocks
    }
}

/// A square 2-D FFT of one size with its plans. Forward results are left transposed
/// (`[kx][ky]`); the inverse takes that layout and returns `[y][x]`.
struct Fft2 {
    n: usize,
    fwd: Arc<dyn Fft<f32>>,
    inv: Arc<dyn Fft<f32>>,
    scratch: usize,
}

impl Fft2 {
    fn new(planner: &mut FftPlanner<f32>, n: usize) -> Self {
        let fwd = planner.plan_fft_forward(n);
        let inv = planner.plan_fft_inverse(n);
        let scratch = fwd.get_inplace_scratch_len().max(inv.get_inplace_scratch_len());
        Fft2 { n, fwd, inv, scratch }
    }

    fn scratch(&self) -> Vec<Complex32> {
        vec![Complex32::default(); self.scratch]
    }

    /// `buf` `[y][x]` -> spectrum `[kx][ky]` (in `buf`).
    fn forward(
        &self,
        buf: &mut Vec<Complex32>,
        tmp: &mut Vec<Complex32>,
        scratch: &mut [Complex32],
    ) {
        self.fwd.process_with_scratch(buf, scratch);
        transpose(buf, tmp, self.n);
        self.fwd.process_with_scratch(tmp, scratch);
        std::mem::swap(buf, tmp);
    }

    /// Spectrum `[kx][ky]` -> unnormalised inverse `[y][x]` (in `buf`), valid for the rows `y` in
    /// `rows` only; rows `kx` with `active[kx] == false` must be zero and are skipped.
    fn inverse(
        &self,
        buf: &mut Vec<Complex32>,
        tmp: &mut Vec<Complex32>,
        scratch: &mut [Complex32],
        active: Option<&[bool]>,
        rows: std::ops::Range<usize>,
    ) {
        let n = self.n;
        match active {
            None => self.inv.process_with_scratch(buf, scratch),
            Some(a) => {
                for (row, on) in buf.chunks_exact_mut(n).zip(a) {
                    if *on {
                        self.inv.process_with_scratch(row, scratch);
                    }
                }
            }
        }
        transpose(buf, tmp, n);
        let (start, end) = (rows.start.min(n) * n, rows.end.min(n) * n);
        self.inv.process_with_scratch(&mut tmp[start..end], scratch);
        std::mem::swap(buf, tmp);
    }
}

fn transpose(src: &[Complex32], dst: &mut Vec<Complex32>, n: usize) {
    dst.resize(n * n, Complex32::default());
    const T: usize = 16;
    for by in (0..n).step_by(T) {
        for bx in (0..n).step_by(T) {
            for y in by..(by + T).min(n) {
                for x in bx..(bx + T).min(n) {
                    dst[x * n + y] = src[y * n + x];
                }
            }
        }
    }
}

/// Symmetric (MATLAB `'symmetric'`) index: -1 -> 0, len -> len - 1.
fn reflect(i: isize, len: usize) -> usize {
    let l = len as isize;
    let mut i = i;
    loop {
        if i < 0 {
            i = -i - 1;
        } else if i >= l {
            i = 2 * l - i - 1;
        } else {
            return i as usize;
        }
    }
}

/// `src` (`w x h`) padded symmetrically by `pre` before and to `out_w x out_h` in total.
fn pad(src: &[f32], w: usize, h: usize, pre: usize, out_w: usize, out_h: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(out_w * out_h);
    for y in 0..out_h {
        let sy = reflect(y as isize - pre as isize, h);
        for x in 0..out_w {
            out.push(src[sy * w + reflect(x as isize - pre as isize, w)]);
        }
    }
    out
}

/// Smallest even 2-3-5-smooth number >= n.
fn smooth_even(n: usize) -> usize {
    (n.max(2)..)
        .find(|&m| {
            let mut r = m;
            for p in [2, 3, 5] {
                while r % p == 0 {
                    r /= p;
                }
            }
            r == 1 && m % 2 == 0
        })
        .unwrap_or(n)
}

/// FFT frequency of bin `k` of an `n`-point transform (`fftshift` of `-n/2 .. n/2 - 1`).
fn freq(k: usize, n: usize) -> f32 {
    if k < n / 2 { k as f32 } else { k as f32 - n as f32 }
}

struct Filter {
    /// Transfer function, `[kx][ky]`.
    g: Vec<f32>,
    /// Rows `kx` where `g` is not all zero.
    active: Vec<bool>,
}

/// A GIST extractor: filters and FFT plans made once, `describe` callable from many threads.
pub struct Gist {
    params: GistParams,
    pre: Fft2,
    pre_gauss: Vec<f32>,
    gabor: Fft2,
    filters: Vec<Filter>,
}

impl Gist {
    /// Plans the FFTs and builds the prefilter and Gabor transfer functions.
    pub fn new(params: GistParams) -> Self {
        let mut planner = FftPlanner::new();
        let s = params.image_size.max(1);
        let np = smooth_even(s + 2 * PREFILT_PAD);
        let s1 = params.fc_prefilt / 2f32.ln().sqrt();
        let pre_gauss: Vec<f32> = (0..np * np)
            .map(|i| {
                let (a, b) = (freq(i / np, np), freq(i % np, np));
                (-(a * a + b * b) / (s1 * s1)).exp()
            })
            .collect();
        let n = s + 2 * params.boundary_extension;
        let mut filters = Vec::new();
        for (scale, &or) in params.orientations_per_scale.iter().enumerate() {
            let f0 = 0.3 / 1.85f32.powi(scale as i32);
            let ang = 16.0 * (or * or) as f32 / (32.0 * 32.0);
            for o in 0..or {
                let theta = std::f32::consts::PI / or as f32 * o as f32;
                let mut g = vec![0.0f32; n * n];
                let mut active = vec![false; n];
                for kx in 0..n {
                    let fx = freq(kx, n);
                    for ky in 0..n {
                        let fy = freq(ky, n);
                        let fr = (fx * fx + fy * fy).sqrt();
                        let mut tr = fy.atan2(fx) + theta;
                        if tr < -std::f32::consts::PI {
                            tr += std::f32::consts::TAU;
                        } else if tr > std::f32::consts::PI {
                            tr -= std::f32::consts::TAU;
                        }
                        let v = (-10.0 * 0.35 * (fr / n as f32 / f0 - 1.0).powi(2)
                            - 2.0 * ang * std::f32::consts::PI * tr * tr)
                            .exp();
                        if v >= ZERO {
                            g[kx * n + ky] = v;
                            active[kx] = true;
                        }
                    }
                }
                filters.push(Filter { g, active });
            }
        }
        Gist {
            pre: Fft2::new(&mut planner, np),
            pre_gauss,
            gabor: Fft2::new(&mut planner, n),
            filters,
            params,
        }
    }

    /// The settings.
    pub fn params(&self) -> &GistParams {
        &self.params
    }

    /// Descriptor length (512 by default).
    pub fn dim(&self) -> usize {
        self.params.dim()
    }

    /// The L2-normalised GIST of an RGB image.
    pub fn describe(&self, img: &image::RgbImage) -> Result<Vec<f32>, HandcraftedError> {
        self.describe_grey(&GreyImage::from_rgb(img)?)
    }

    /// The L2-normalised GIST of a grey image (values in any range: it is stretched to 0..255).
    pub fn describe_grey(&self, grey: &GreyImage) -> Result<Vec<f32>, HandcraftedError> {
        let s = self.params.image_size;
        if s < 2 * self.params.number_blocks || self.params.number_blocks == 0 {
            return Err(HandcraftedError::BadImage {
                width: grey.width() as u32,
                height: grey.height() as u32,
                reason: format!("invalid GIST settings {:?}", self.params),
            });
        }
        let img = grey.resize_crop_square(s);
        let (lo, hi) = img
            .data()
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
        if !lo.is_finite() || !hi.is_finite() {
            return Err(HandcraftedError::BadImage {
                width: grey.width() as u32,
                height: grey.height() as u32,
                reason: "non-finite pixel".into(),
            });
        }
        let span = if hi > lo { 255.0 / (hi - lo) } else { 0.0 };
        let stretched: Vec<f32> = img.data().iter().map(|v| (v - lo) * span).collect();
        let pre = self.prefilter(&stretched, s);
        // Gabor bank.
        let be = self.params.boundary_extension;
        let n = self.gabor.n;
        let padded = pad(&pre, s, s, be, n, n);
        let mut spec: Vec<Complex32> = padded.iter().map(|v| Complex32::new(*v, 0.0)).collect();
        let mut tmp = Vec::new();
        let mut scratch = self.gabor.scratch();
        self.gabor.forward(&mut spec, &mut tmp, &mut scratch);
        let nb = self.params.number_blocks;
        let edges: Vec<usize> = (0..=nb).map(|i| i * s / nb).collect();
        let per_filter: Vec<Vec<f32>> = self
            .filters
            .par_iter()
            .map_init(
                || (Vec::with_capacity(n * n), Vec::with_capacity(n * n), self.gabor.scratch()),
                |(buf, tmp, scratch), f| {
                    buf.clear();
                    buf.resize(n * n, Complex32::default());
                    for (kx, on) in f.active.iter().enumerate() {
                        if *on {
                            let r = kx * n..(kx + 1) * n;
                            for ((o, c), g) in
                                buf[r.clone()].iter_mut().zip(&spec[r.clone()]).zip(&f.g[r])
                            {
                                *o = c * *g;
                            }
                        }
                    }
                    self.gabor.inverse(buf, tmp, scratch, Some(&f.active), be..be + s);
                    // Block means of |output| over the unpadded image, column-major blocks.
                    let mut v = vec![0.0f32; nb * nb];
                    for bx in 0..nb {
                        for by in 0..nb {
                            let mut acc = 0.0f32;
                            for y in edges[by]..edges[by + 1] {
                                let row = &buf[(y + be) * n + be..(y + be) * n + be + s];
                                acc += row[edges[bx]..edges[bx + 1]]
                                    .iter()
                                    .map(|c| c.norm_sqr().sqrt())
                                    .sum::<f32>();
                            }
                            let cnt =
                                ((edges[by + 1] - edges[by]) * (edges[bx + 1] - edges[bx])) as f32;
                            v[bx * nb + by] = acc / cnt / (n * n) as f32;
                        }
                    }
                    v
                },
            )
            .collect();
        let mut out = per_filter.concat();
        l2_normalise(&mut out);
        Ok(out)
    }

    /// `prefilt.m`: log, whitening and local contrast normalisation of the `s x s` image.
    fn prefilter(&self, img: &[f32], s: usize) -> Vec<f32> {
        let np = self.pre.n;
        let logged: Vec<f32> = img.iter().map(|v| (v + 1.0).ln()).collect();
        let inner = s + 2 * PREFILT_PAD;
        let p1 = pad(&logged, s, s, PREFILT_PAD, inner, inner);
        let p = pad(&p1, inner, inner, 0, np, np);
        let scale = 1.0 / (np * np) as f32;
        let mut scratch = self.pre.scratch();
        let mut tmp = Vec::new();
        let lowpass =
            |data: &[f32], tmp: &mut Vec<Complex32>, scratch: &mut [Complex32]| -> Vec<Complex32> {
                let mut buf: Vec<Complex32> =
                    data.iter().map(|v| Complex32::new(*v, 0.0)).collect();
                self.pre.forward(&mut buf, tmp, scratch);
                buf.iter_mut().zip(&self.pre_gauss).for_each(|(c, g)| *c *= *g * scale);
                self.pre.inverse(&mut buf, tmp, scratch, None, 0..np);
                buf
            };
        let low = lowpass(&p, &mut tmp, &mut scratch);
        let white: Vec<f32> = p.iter().zip(&low).map(|(v, l)| v - l.re).collect();
        let sq: Vec<f32> = white.iter().map(|v| v * v).collect();
        let local = lowpass(&sq, &mut tmp, &mut scratch);
        let mut out = Vec::with_capacity(s * s);
        for y in PREFILT_PAD..PREFILT_PAD + s {
            for x in PREFILT_PAD..PREFILT_PAD + s {
                let i = y * np + x;
                out.push(white[i] / (0.2 + local[i].norm().sqrt()));
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn orientation_energy(g: &[f32]) -> [f32; 8] {
        let mut e = [0.0f32; 8];
        for (i, v) in g.iter().enumerate() {
            e[(i / 16) % 8] += v;
        }
        e
    }

    fn argmax(e: &[f32]) -> usize {
        e.iter()
            .enumerate()
            .fold((0, f32::NEG_INFINITY), |b, (i, v)| if *v > b.1 { (i, *v) } else { b })
            .0
    }

    #[test]
    fn dims_norm_and_stripe_orientations() {
        let gist = Gist::new(GistParams::default());
        assert_eq!(gist.dim(), 512);
        // Vertical stripes (intensity varies along x): energy on the fx axis -> orientation 0.
        let v = GreyImage::from_fn(300, 240, |x, _| (x as f32 * 0.4).sin());
        let g = gist.describe_grey(&v).expect("gist");
        assert_eq!(g.len(), 512);
        assert!((g.iter().map(|x| x * x).sum::<f32>().sqrt() - 1.0).abs() < 1e-5);
        assert!(g.iter().all(|x| x.is_finite() && *x >= 0.0));
        assert_eq!(argmax(&orientation_energy(&g)), 0, "{:?}", orientation_energy(&g));
        // Horizontal stripes: the fy axis -> orientation 4 (pi / 2).
        let h = GreyImage::from_fn(300, 240, |_, y| (y as f32 * 0.4).sin());
        let gh = gist.describe_grey(&h).expect("gist");
        assert_eq!(argmax(&orientation_energy(&gh)), 4, "{:?}", orientation_energy(&gh));
    }

    #[test]
    fn invariant_to_affine_intensity_and_distinguishes_scenes() {
        let gist = Gist::new(GistParams::default());
        let scene = |x: usize, y: usize| {
            ((x as f32 * 0.05).sin() * (y as f32 * 0.13).cos() + ((x + y) % 37) as f32 / 37.0) * 0.5
        };
        let a = gist.describe_grey(&GreyImage::from_fn(320, 240, scene)).expect("gist");
        let b = gist
            .describe_grey(&GreyImage::from_fn(320, 240, |x, y| 0.3 * scene(x, y) + 0.2))
            .expect("gist");
        let other = gist
            .describe_grey(&GreyImage::from_fn(320, 240, |x, y| ((x / 9 + y / 17) % 3) as f32))
            .expect("gist");
        let dist = |p: &[f32], q: &[f32]| {
            p.iter().zip(q).map(|(x, y)| (x - y).powi(2)).sum::<f32>().sqrt()
        };
        assert!(dist(&a, &b) < 1e-3, "{}", dist(&a, &b));
        assert!(dist(&a, &other) > 0.1, "{}", dist(&a, &other));
        // A flat image is finite (all zero before normalisation is allowed).
        let flat = gist.describe_grey(&GreyImage::from_fn(64, 64, |_, _| 0.5)).expect("gist");
        assert!(flat.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn padding_and_sizes() {
        assert_eq!(smooth_even(266), 270);
        assert_eq!(smooth_even(320), 320);
        assert_eq!(pad(&[1.0, 2.0, 3.0], 3, 1, 2, 7, 1), vec![2.0, 1.0, 1.0, 2.0, 3.0, 3.0, 2.0]);
    }
}
