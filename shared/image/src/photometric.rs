//! Seeded photometric transforms for the SYNTHETIC lighting suite of `dejavu eval --lighting`.
//!
//! Each transform maps an RGB image to a new one, working in f32 on the 0..255 scale and rounding
//! and clamping at the end. Noise comes from a ChaCha8 generator seeded by the caller (the
//! evaluator passes `seed + image index`), so every run produces the same images. The suite
//! ([`suite`]):
//!
//! | name | what |
//! | --- | --- |
//! | `gamma0.4` | `255 (x/255)^0.4` - brightens shadows (over-exposure) |
//! | `gamma2.5` | `255 (x/255)^2.5` - crushes shadows (under-exposure) |
//! | `brightness0.3` | `0.3 x` - a third of the light |
//! | `low-contrast` | `m + 0.3 (x - m)`, `m` the image's mean grey level |
//! | `colour-cast` | R x1.25, G x1.0, B x0.7 (sodium-lamp warm cast) |
//! | `noise` | additive Gaussian sensor noise, sigma 12, independent per channel |
//! | `dusk` | `0.35 x`, then R x0.8, G x0.9, B x1.15 (bluer), then Gaussian noise sigma 8 |
//!
//! These are synthetic stand-ins for lighting change, labelled as such wherever results appear.

use image::RgbImage;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::{RngCore, SeedableRng};

/// One photometric transform.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Photometric {
    /// `255 (x/255)^g`.
    Gamma(f32),
    /// `k x`.
    Brightness(f32),
    /// `m + k (x - m)` around the image's mean level `m`.
    Contrast(f32),
    /// Per-channel gains (R, G, B).
    ColourCast([f32; 3]),
    /// Additive Gaussian noise with this standard deviation (0..255 scale).
    Noise(f32),
    /// Darker (x0.35), bluer (R x0.8, G x0.9, B x1.15) and noisier (sigma 8).
    Dusk,
}

/// A named transform of the suite.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transform {
    /// Its name in reports.
    pub name: &'static str,
    /// What it does to the image.
    pub op: Photometric,
}

/// The synthetic lighting suite, in report order.
pub fn suite() -> Vec<Transform> {
    vec![
        Transform { name: "gamma0.4", op: Photometric::Gamma(0.4) },
        Transform { name: "gamma2.5", op: Photometric::Gamma(2.5) },
        Transform { name: "brightness0.3", op: Photometric::Brightness(0.3) },
        Transform { name: "low-contrast", op: Photometric::Contrast(0.3) },
        Transform { name: "colour-cast", op: Photometric::ColourCast([1.25, 1.0, 0.7]) },
        Transform { name: "noise", op: Photometric::Noise(12.0) },
        Transform { name: "dusk", op: Photometric::Dusk },
    ]
}

/// Standard normal samples by the Box-Muller transform.
struct Gaussian {
    rng: ChaCha8Rng,
    spare: Option<f32>,
}

impl Gaussian {
    fn new(seed: u64) -> Self {
        Gaussian { rng: ChaCha8Rng::seed_from_u64(seed), spare: None }
    }

    fn uniform(&mut self) -> f64 {
        // (0, 1]: never 0, so ln() is finite.
        (f64::from(self.rng.next_u32()) + 1.0) / 4_294_967_296.0
    }

    fn sample(&mut self) -> f32 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let (u, v) = (self.uniform(), self.uniform());
        let r = (-2.0 * u.ln()).sqrt();
        let t = std::f64::consts::TAU * v;
        self.spare = Some((r * t.sin()) as f32);
        (r * t.cos()) as f32
    }
}

fn map_pixels(img: &RgbImage, mut f: impl FnMut([f32; 3]) -> [f32; 3]) -> RgbImage {
    let mut out = img.clone();
    for p in out.pixels_mut() {
        let [r, g, b] = f([f32::from(p.0[0]), f32::from(p.0[1]), f32::from(p.0[2])]);
        p.0 = [r, g, b].map(|v| v.round().clamp(0.0, 255.0) as u8);
    }
    out
}

impl Photometric {
    /// Applies the transform; `seed` drives the noise (unused by noise-free transforms).
    pub fn apply(&self, img: &RgbImage, seed: u64) -> RgbImage {
        match *self {
            Photometric::Gamma(g) => map_pixels(img, |c| c.map(|v| 255.0 * (v / 255.0).powf(g))),
            Photometric::Brightness(k) => map_pixels(img, |c| c.map(|v| k * v)),
            Photometric::Contrast(k) => {
                let n = (img.width() as f64 * img.height() as f64 * 3.0).max(1.0);
                let mean = (img.as_raw().iter().map(|&v| f64::from(v)).sum::<f64>() / n) as f32;
                map_pixels(img, |c| c.map(|v| mean + k * (v - mean)))
            }
            Photometric::ColourCast(gain) => {
                map_pixels(img, |c| [c[0] * gain[0], c[1] * gain[1], c[2] * gain[2]])
            }
            Photometric::Noise(sigma) => {
                let mut g = Gaussian::new(seed);
                map_pixels(img, |c| c.map(|v| v + sigma * g.sample()))
            }
            Photometric::Dusk => {
                let mut g = Gaussian::new(seed);
                map_pixels(img, |c| {
                    let gain = [0.8, 0.9, 1.15];
                    [0, 1, 2].map(|i| 0.35 * c[i] * gain[i] + 8.0 * g.sample())
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grey(v: u8) -> RgbImage {
        RgbImage::from_pixel(4, 3, image::Rgb([v, v, v]))
    }

    #[test]
    fn deterministic_point_transforms() {
        assert_eq!(Photometric::Gamma(0.4).apply(&grey(64), 0).get_pixel(0, 0).0, [147; 3]); // 255*(64/255)^0.4 = 146.8
        assert_eq!(Photometric::Gamma(2.5).apply(&grey(128), 0).get_pixel(0, 0).0, [46; 3]); // 255*(128/255)^2.5 = 45.5
        assert_eq!(Photometric::Brightness(0.3).apply(&grey(200), 0).get_pixel(1, 1).0, [60; 3]);
        assert_eq!(
            Photometric::ColourCast([1.25, 1.0, 0.7]).apply(&grey(100), 0).get_pixel(0, 0).0,
            [125, 100, 70]
        );
        let mut img = grey(100);
        img.put_pixel(0, 0, image::Rgb([200, 200, 200]));
        // mean = (11*100 + 200) / 12 = 108.33; 200 -> 108.33 + 0.3 * 91.67 = 135.8
        assert_eq!(Photometric::Contrast(0.3).apply(&img, 0).get_pixel(0, 0).0, [136; 3]);
    }

    #[test]
    fn noise_is_seeded_and_about_the_right_size() {
        let img = RgbImage::from_pixel(64, 64, image::Rgb([128, 128, 128]));
        let a = Photometric::Noise(12.0).apply(&img, 7);
        assert_eq!(a, Photometric::Noise(12.0).apply(&img, 7));
        assert_ne!(a, Photometric::Noise(12.0).apply(&img, 8));
        let n = a.as_raw().len() as f64;
        let var = a.as_raw().iter().map(|&v| (f64::from(v) - 128.0).powi(2)).sum::<f64>() / n;
        assert!((var.sqrt() - 12.0).abs() < 0.6, "sigma {}", var.sqrt());
    }

    #[test]
    fn dusk_is_darker_and_bluer() {
        let img = RgbImage::from_pixel(32, 32, image::Rgb([150, 150, 150]));
        let d = Photometric::Dusk.apply(&img, 1);
        let mean = |c: usize| d.pixels().map(|p| f64::from(p.0[c])).sum::<f64>() / 1024.0;
        assert!(mean(2) > mean(0) + 10.0 && mean(0) < 60.0, "r {} b {}", mean(0), mean(2));
        assert_eq!(suite().len(), 7);
    }
}
