//! Network input from an image: resize to the model's input size (whole image by default, or
//! shorter side + centre crop), then C,H,W planes in B, G, R order, minus the model's mean,
//! times its scale (Caffe's `transformer` convention).

use dejavu_net::{Preprocess, ResizeMode};
use image::RgbImage;

use crate::error::ImageError;
use crate::resize::Resampler;

/// Turns images into network inputs; keeps its resampling coefficients and buffers, so a stream
/// of same-size frames is preprocessed without allocating.
#[derive(Clone, Debug)]
pub struct Preprocessor {
    /// The model's preprocessing (input size, resize mode, mean, scale).
    pub preprocess: Preprocess,
    resampler: Resampler,
    resized: Vec<u8>,
}

/// Size of the intermediate resize and the crop offset for an input of `w x h`.
pub fn resize_plan(pre: &Preprocess, w: usize, h: usize) -> (usize, usize, usize, usize) {
    let (tw, th) = (pre.input_w, pre.input_h);
    match pre.resize {
        ResizeMode::Whole => (tw, th, 0, 0),
        ResizeMode::CenterCrop => {
            // shorter side to the target, aspect kept (rounded), then the centre window
            let s = (tw as f64 / w as f64).max(th as f64 / h as f64);
            let rw = ((w as f64 * s).round() as usize).max(tw);
            let rh = ((h as f64 * s).round() as usize).max(th);
            (rw, rh, (rw - tw) / 2, (rh - th) / 2)
        }
    }
}

impl Preprocessor {
    /// A preprocessor for `preprocess`; an empty input size is an error.
    pub fn new(preprocess: Preprocess) -> Result<Self, ImageError> {
        if preprocess.input_w == 0 || preprocess.input_h == 0 {
            return Err(ImageError::Preprocess(format!(
                "input size {}x{} is empty",
                preprocess.input_w, preprocess.input_h
            )));
        }
        if !preprocess.scale.is_finite() || preprocess.mean_bgr.iter().any(|m| !m.is_finite()) {
            return Err(ImageError::Preprocess("mean and scale must be finite".into()));
        }
        Ok(Self { preprocess, resampler: Resampler::new(), resized: Vec::new() })
    }

    /// Values per image: `3 * input_h * input_w`.
    pub fn input_len(&self) -> usize {
        3 * self.preprocess.input_h * self.preprocess.input_w
    }

    /// Preprocess an image into `out` (exactly [`Self::input_len`] values).
    pub fn run(&mut self, img: &RgbImage, out: &mut [f32]) -> Result<(), ImageError> {
        self.run_raw(img.as_raw(), img.width() as usize, img.height() as usize, "image", out)
    }

    /// Preprocess packed RGB bytes (`w * h * 3`, row-major) into `out`; `name` labels errors.
    pub fn run_raw(
        &mut self,
        rgb: &[u8],
        w: usize,
        h: usize,
        name: &str,
        out: &mut [f32],
    ) -> Result<(), ImageError> {
        let expected = w * h * 3;
        if rgb.len() != expected || w == 0 || h == 0 {
            return Err(ImageError::RawSize {
                name: name.to_owned(),
                got: rgb.len(),
                expected,
                width: w,
                height: h,
            });
        }
        let (tw, th) = (self.preprocess.input_w, self.preprocess.input_h);
        let plane = tw * th;
        if out.len() != 3 * plane {
            return Err(ImageError::OutputSize {
                got: out.len(),
                expected: 3 * plane,
                batch: 1,
                h: th,
                w: tw,
            });
        }
        let (rw, rh, x0, y0) = resize_plan(&self.preprocess, w, h);
        self.resized.resize(rw * rh * 3, 0);
        self.resampler.resize(rgb, w, h, &mut self.resized, rw, rh);
        let [mb, mg, mr] = self.preprocess.mean_bgr;
        let scale = self.preprocess.scale;
        let (bp, rest) = out.split_at_mut(plane);
        let (gp, rp) = rest.split_at_mut(plane);
        for y in 0..th {
            // The crop (x0, y0, tw, th) lies inside the rw x rh resized frame (`resize_plan`),
            // and each plane holds th rows of tw values (checked above).
            let row = &self.resized[(y + y0) * rw * 3 + x0 * 3..(y + y0) * rw * 3 + (x0 + tw) * 3];
            let o = y * tw..(y + 1) * tw;
            let (b, g, r) = (&mut bp[o.clone()], &mut gp[o.clone()], &mut rp[o]);
            for (((px, b), g), r) in row.chunks_exact(3).zip(b).zip(g).zip(r) {
                *r = (f32::from(px[0]) - mr) * scale;
                *g = (f32::from(px[1]) - mg) * scale;
                *b = (f32::from(px[2]) - mb) * scale;
            }
        }
        Ok(())
    }

    /// Preprocess a batch into `out` (`images.len() * input_len()` values, image-major).
    pub fn run_batch(&mut self, images: &[&RgbImage], out: &mut [f32]) -> Result<(), ImageError> {
        let n = self.input_len();
        if out.len() != images.len() * n {
            return Err(ImageError::OutputSize {
                got: out.len(),
                expected: images.len() * n,
                batch: images.len(),
                h: self.preprocess.input_h,
                w: self.preprocess.input_w,
            });
        }
        for (img, chunk) in images.iter().zip(out.chunks_exact_mut(n)) {
            self.run(img, chunk)?;
        }
        Ok(())
    }
}

/// One-off preprocessing of an image (allocates; use [`Preprocessor`] for streams).
pub fn to_input(img: &RgbImage, pre: &Preprocess) -> Result<Vec<f32>, ImageError> {
    let mut p = Preprocessor::new(pre.clone())?;
    let mut out = vec![0.0; p.input_len()];
    p.run(img, &mut out)?;
    Ok(out)
}

/// Resize an RGB image with the Pillow-compatible bilinear filter (see [`crate::resize`]).
pub fn resize_rgb(img: &RgbImage, w: u32, h: u32) -> RgbImage {
    let mut out = vec![0u8; w as usize * h as usize * 3];
    if w > 0 && h > 0 && img.width() > 0 && img.height() > 0 {
        Resampler::new().resize(
            img.as_raw(),
            img.width() as usize,
            img.height() as usize,
            &mut out,
            w as usize,
            h as usize,
        );
    }
    RgbImage::from_raw(w, h, out).expect("the buffer holds exactly w x h RGB pixels")
}
