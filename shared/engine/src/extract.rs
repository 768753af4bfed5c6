//! Whole-image descriptors: preprocess, forward, flatten C,H,W, L2-normalise (the paper's eq. 1).

use dejavu_image::{Preprocessor, RgbImage};
use dejavu_net::Model;

use crate::{Backend, Descriptors, EngineError};

/// Keeps the model's metadata beside a backend and turns images into descriptors.
pub struct Extractor {
    /// The network's metadata (name, preprocessing, layers).
    pub model: Model,
    /// The backend that runs it.
    pub backend: Box<dyn Backend>,
    /// Made on first use of [`Extractor::describe`]; keeps its resize buffers between calls.
    pre: Option<Preprocessor>,
    /// The batch's network input, reused between calls.
    input: Vec<f32>,
}

/// Scales `v` to unit L2 norm in place. Returns `false` (and leaves `v` all zeros) when its norm
/// is zero; a vector holding NaN or infinity is also left unnormalised and returns `false`.
pub fn l2_normalize(v: &mut [f32]) -> bool {
    // Eight f64 lanes summed at the end: a single running sum is one dependency chain, slow
    // on the 800 000-value early layers; independent lanes vectorise.
    let mut lanes = [0.0f64; 8];
    let chunks = v.chunks_exact(8);
    let tail: f64 = chunks.remainder().iter().map(|&x| f64::from(x) * f64::from(x)).sum();
    for c in chunks {
        for (s, &x) in lanes.iter_mut().zip(c) {
            *s += f64::from(x) * f64::from(x);
        }
    }
    let sq = lanes.iter().sum::<f64>() + tail;
    if !sq.is_finite() {
        return false;
    }
    if sq == 0.0 {
        v.fill(0.0);
        return false;
    }
    let inv = (1.0 / sq.sqrt()) as f32;
    v.iter_mut().for_each(|x| *x *= inv);
    true
}

impl Extractor {
    /// An extractor of `model` on `backend`.
    pub fn new(model: Model, backend: Box<dyn Backend>) -> Self {
        Self { model, backend, pre: None, input: Vec::new() }
    }

    /// Descriptors of `layers` for `images`: each image is preprocessed as the model says
    /// (resize, BGR, mean, scale), the batch runs in one forward, and every layer's blob is
    /// flattened in C,H,W order and L2-normalised. One [`Descriptors`] per layer.
    pub fn describe(
        &mut self,
        images: &[RgbImage],
        layers: &[String],
    ) -> Result<Vec<Descriptors>, EngineError> {
        let pre_err = |e: dejavu_image::ImageError| EngineError::Invalid {
            model: self.model.name.clone(),
            message: format!("preprocessing: {e}"),
        };
        if self.pre.is_none() {
            self.pre = Some(Preprocessor::new(self.model.preprocess.clone()).map_err(pre_err)?);
        }
        let mut input = std::mem::take(&mut self.input);
        input.resize(images.len() * self.input_len(), 0.0);
        let refs: Vec<&RgbImage> = images.iter().collect();
        let res = match self.pre.as_mut() {
            Some(pre) => pre.run_batch(&refs, &mut input).map_err(pre_err),
            None => Ok(()),
        };
        let out = res.and_then(|()| self.describe_inputs(&input, images.len(), layers));
        self.input = input;
        out
    }

    /// Values per image of the network input.
    pub fn input_len(&self) -> usize {
        let p = &self.model.preprocess;
        3 * p.input_w * p.input_h
    }

    /// Descriptors of `layers` for `batch` preprocessed inputs (`batch * input_len()` values,
    /// N x C x H x W). One [`Descriptors`] per layer, rows in input order.
    pub fn describe_inputs(
        &mut self,
        input: &[f32],
        batch: usize,
        layers: &[String],
    ) -> Result<Vec<Descriptors>, EngineError> {
        let taps: Vec<&str> = layers.iter().map(String::as_str).collect();
        let blobs = self.backend.forward(input, batch, &taps)?;
        let mut out = Vec::with_capacity(layers.len());
        for (layer, mut data) in layers.iter().zip(blobs) {
            let dim = data.len().checked_div(batch).unwrap_or(0);
            if dim == 0 {
                out.push(Descriptors { layer: layer.clone(), dim, data });
                continue;
            }
            for (row, v) in data.chunks_exact_mut(dim).enumerate() {
                if let Some(bad) = v.iter().position(|x| !x.is_finite()) {
                    return Err(EngineError::Invalid {
                        model: self.model.name.clone(),
                        message: format!(
                            "layer '{layer}' of image {row} of the batch holds a non-finite value ({} at index {bad}); the weights or the input are broken",
                            v[bad]
                        ),
                    });
                }
                if !l2_normalize(v) {
                    tracing::warn!(model = %self.model.name, layer = %layer, image = row, "all-zero descriptor: kept as a zero vector");
                }
            }
            out.push(Descriptors { layer: layer.clone(), dim, data });
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::l2_normalize;

    #[test]
    fn l2_normalize_unit_zero_and_nan() {
        let mut v = vec![3.0, 4.0];
        assert!(l2_normalize(&mut v));
        assert_eq!(v, vec![0.6, 0.8]);
        let mut z = vec![0.0; 4];
        assert!(!l2_normalize(&mut z));
        assert!(z.iter().all(|x| *x == 0.0));
        let mut n = vec![1.0, f32::NAN];
        assert!(!l2_normalize(&mut n));
        // Tiny values do not underflow to NaN.
        let mut t = vec![1e-30f32; 8];
        assert!(l2_normalize(&mut t));
        assert!(t.iter().all(|x| (x - 8f32.sqrt().recip()).abs() < 1e-6));
    }
}
