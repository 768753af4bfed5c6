//! A single-channel `f32` image, the working format of GIST and dense SIFT.

use crate::HandcraftedError;

/// A grey image, row-major, values nominally in `[0, 1]`.
#[derive(Debug, Clone, PartialEq)]
pub struct GreyImage {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl GreyImage {
    /// Wraps `data` (row-major, `width * height` values).
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Result<Self, HandcraftedError> {
        if width == 0 || height == 0 || data.len() != width * height {
            return Err(HandcraftedError::BadImage {
                width: width as u32,
                height: height as u32,
                reason: format!("{} values for a {width}x{height} grey image", data.len()),
            });
        }
        Ok(GreyImage { width, height, data })
    }

    /// A grey image from `f(x, y)`.
    pub fn from_fn(width: usize, height: usize, f: impl Fn(usize, usize) -> f32) -> Self {
        let mut data = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x, y));
            }
        }
        GreyImage { width, height, data }
    }

    /// Luma of an RGB image (ITU-R BT.601 weights, as MATLAB `rgb2gray`), scaled to `[0, 1]`.
    pub fn from_rgb(img: &image::RgbImage) -> Result<Self, HandcraftedError> {
        let (w, h) = img.dimensions();
        if w == 0 || h == 0 {
            return Err(HandcraftedError::BadImage {
                width: w,
                height: h,
                reason: "empty image".into(),
            });
        }
        let data = img
            .pixels()
            .map(|p| {
                (0.2989 * f32::from(p.0[0])
                    + 0.5870 * f32::from(p.0[1])
                    + 0.1140 * f32::from(p.0[2]))
                    / 255.0
            })
            .collect();
        Ok(GreyImage { width: w as usize, height: h as usize, data })
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// The pixels, row-major.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Resized to `new_w x new_h` with a separable triangle (bilinear) filter whose support grows
    /// with the shrink factor, so that shrinking is antialiased (as Pillow / MATLAB `imresize`).
    pub fn resize(&self, new_w: usize, new_h: usize) -> GreyImage {
        let new_w = new_w.max(1);
        let new_h = new_h.max(1);
        // Horizontal pass: height x new_w.
        let hw = resample_weights(self.width, new_w);
        let mut tmp = vec![0.0f32; self.height * new_w];
        for y in 0..self.height {
            let row = &self.data[y * self.width..(y + 1) * self.width];
            let out = &mut tmp[y * new_w..(y + 1) * new_w];
            for (o, (start, ws)) in out.iter_mut().zip(&hw) {
                *o = ws.iter().zip(&row[*start..]).map(|(w, v)| w * v).sum();
            }
        }
        // Vertical pass.
        let vw = resample_weights(self.height, new_h);
        let mut data = vec![0.0f32; new_h * new_w];
        for (oy, (start, ws)) in vw.iter().enumerate() {
            let out = &mut data[oy * new_w..(oy + 1) * new_w];
            for (k, w) in ws.iter().enumerate() {
                let row = &tmp[(start + k) * new_w..(start + k + 1) * new_w];
                for (o, v) in out.iter_mut().zip(row) {
                    *o += w * v;
                }
            }
        }
        GreyImage { width: new_w, height: new_h, data }
    }

    /// Scaled (aspect kept) so that the longer side is `side` pixels.
    pub fn resize_longer_side(&self, side: usize) -> GreyImage {
        let long = self.width.max(self.height);
        if long == side {
            return self.clone();
        }
        let s = side as f64 / long as f64;
        let w = ((self.width as f64 * s).round() as usize).max(1);
        let h = ((self.height as f64 * s).round() as usize).max(1);
        self.resize(w, h)
    }

    /// Scaled (aspect kept) so that the shorter side is `side`, then centre-cropped to
    /// `side x side` (MATLAB `imresizecrop`, as `LMgist`).
    pub fn resize_crop_square(&self, side: usize) -> GreyImage {
        let short = self.width.min(self.height);
        let s = side as f64 / short as f64;
        let w = ((self.width as f64 * s).round() as usize).max(side);
        let h = ((self.height as f64 * s).round() as usize).max(side);
        let r = if w == self.width && h == self.height { self.clone() } else { self.resize(w, h) };
        let x0 = (w - side) / 2;
        let y0 = (h - side) / 2;
        let mut data = Vec::with_capacity(side * side);
        for y in y0..y0 + side {
            data.extend_from_slice(&r.data[y * w + x0..y * w + x0 + side]);
        }
        GreyImage { width: side, height: side, data }
    }
}

/// For each output sample: the first input index and the normalised filter weights.
fn resample_weights(n_in: usize, n_out: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = n_in as f64 / n_out as f64;
    let support = scale.max(1.0); // triangle half-width in input pixels
    (0..n_out)
        .map(|o| {
            let centre = (o as f64 + 0.5) * scale;
            let lo = ((centre - support).floor().max(0.0)) as usize;
            let hi = ((centre + support).ceil() as usize).min(n_in);
            let mut ws: Vec<f64> = (lo..hi)
                .map(|i| (1.0 - ((i as f64 + 0.5 - centre) / support).abs()).max(0.0))
                .collect();
            let sum: f64 = ws.iter().sum();
            if sum > 0.0 {
                ws.iter_mut().for_each(|w| *w /= sum);
            } else {
                // Degenerate (cannot happen for n_in >= 1): nearest sample.
                ws = vec![0.0; hi - lo];
                if let Some(w) = ws.first_mut() {
                    *w = 1.0;
                }
            }
            (lo, ws.into_iter().map(|w| w as f32).collect())
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resize_keeps_constant_and_shrinks_sizes() {
        let g = GreyImage::from_fn(640, 480, |_, _| 0.25);
        let r = g.resize_longer_side(320);
        assert_eq!((r.width(), r.height()), (320, 240));
        assert!(r.data().iter().all(|v| (v - 0.25).abs() < 1e-5));
        let c = g.resize_crop_square(256);
        assert_eq!((c.width(), c.height()), (256, 256));
        let up = GreyImage::from_fn(10, 8, |x, _| x as f32).resize(20, 16);
        assert_eq!(up.data().len(), 320);
    }

    #[test]
    fn bad_sizes_are_errors() {
        assert!(GreyImage::new(0, 3, vec![]).is_err());
        assert!(GreyImage::new(2, 2, vec![0.0; 3]).is_err());
        assert!(GreyImage::from_rgb(&image::RgbImage::new(0, 0)).is_err());
    }
}
