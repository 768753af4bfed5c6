//! Whole-image descriptors: preprocess, forward, flatten C,H,W, L2-normalise (the paper's eq. 1).

use dejavu_net::Model;

use crate::{Backend, Descriptors, EngineError};

/// Keeps the model's metadata beside a backend and turns images into descriptors.
pub struct Extractor {
    pub model: Model,
    pub backend: Box<dyn Backend>,
}

/// Scales `v` to unit L2 norm in place. Returns `false` (and leaves `v` all zeros) when its norm
/// is zero; a vector holding NaN or infinity is also left unnormalised and returns `false`.
pub fn l2_normalize(v: &mut [f32]) -> bool {
    let sq: f64 = v.iter().map(|&x| f64::from(x) * f64::from(x)).sum();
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
    pub fn new(model: Model, backend: Box<dyn Backend>) -> Self {
        Self { model, backend }
    }

    /// Values per image of the network input.
    pub fn input_len(&self) -> usize {
        let p = &self.model.preprocess;
        3 * p.input_w * p.input_h
    }

    /// Descriptors of `layers` for `batch` preprocessed inputs (`batch * input_len()` values,
    /// N x C x H x W). One [`Descriptors`] per layer, rows in input order.
    pub fn describe_inputs(&mut self, input: &[f32], batch: usize, layers: &[String]) -> Result<Vec<Descriptors>, EngineError> {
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
