//! # dejavu-engine
//!
//! Runs a [`dejavu_net::Model`]: the [`Backend`] trait that every backend (CPU here, wgpu in
//! `dejavu-engine-wgpu`) answers to, the CPU backend, and the [`Extractor`] that turns images
//! into L2-normalised whole-image descriptors taken from any set of named layers ("taps").

#![warn(missing_docs)]

pub mod cpu;
mod extract;

pub use cpu::CpuBackend;
pub use extract::{Extractor, l2_normalize};

use dejavu_net::Model;

/// Which backend runs the network.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum BackendKind {
    /// The CPU backend ([`CpuBackend`]).
    #[default]
    Cpu,
    /// A hardware GPU through wgpu; an error when there is none.
    Gpu,
    /// A hardware GPU when present, else the CPU backend.
    Auto,
    /// wgpu on a software adapter (lavapipe / llvmpipe): for tests only, it is slow.
    Software,
}

/// A network runner. `forward` takes `batch` images laid out N x C x H x W (the model's input
/// size) and returns, for each name in `taps` in that order, the blob of that name for the whole
/// batch (`batch * shape.len()` values, image-major, each image C,H,W order). It computes no
/// layer past the deepest requested tap.
pub trait Backend: Send {
    /// Human-readable backend description ("cpu (2 threads)", "wgpu: NVIDIA H100 (Vulkan)").
    fn name(&self) -> String;
    /// Runs `batch` images through the network up to the deepest of `taps` and returns each
    /// tap's blob for the whole batch (see the trait's docs).
    fn forward(
        &mut self,
        input: &[f32],
        batch: usize,
        taps: &[&str],
    ) -> Result<Vec<Vec<f32>>, EngineError>;
}

/// Errors of planning and running a network.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// A requested tap names no layer or blob of the network.
    #[error("model {model}: unknown layer or blob '{name}'; valid taps: {valid}")]
    UnknownTap {
        /// The model.
        model: String,
        /// The tap asked for.
        name: String,
        /// The valid tap names, comma-separated.
        valid: String,
    },
    /// The input slice does not hold `batch` images of the network's input shape.
    #[error(
        "model {model}: input has {got} values, expected {expected} ({batch} image(s) of {shape})"
    )]
    InputSize {
        /// The model.
        model: String,
        /// Values given.
        got: usize,
        /// Values expected.
        expected: usize,
        /// Images in the batch.
        batch: usize,
        /// One image's input shape.
        shape: String,
    },
    /// The network cannot be planned or run as given (unsupported layer, bad weights, ...).
    #[error("model {model}: {message}")]
    Invalid {
        /// The model.
        model: String,
        /// What is wrong.
        message: String,
    },
    /// The backend failed (threads, device).
    #[error("backend {backend}: {message}")]
    Backend {
        /// The backend.
        backend: String,
        /// What failed.
        message: String,
    },
}

/// Descriptors of one layer for a set of images: `rows x dim`, each row L2-normalised.
#[derive(Clone, Debug, PartialEq)]
pub struct Descriptors {
    /// The tapped layer or blob.
    pub layer: String,
    /// Values per descriptor.
    pub dim: usize,
    /// The rows, image-major.
    pub data: Vec<f32>,
}

impl Descriptors {
    /// Number of descriptors (images).
    pub fn rows(&self) -> usize {
        self.data.len().checked_div(self.dim).unwrap_or(0)
    }
    /// Descriptor `i`, if there is one.
    pub fn row(&self, i: usize) -> Option<&[f32]> {
        self.data.get(i * self.dim..(i + 1) * self.dim)
    }
}

/// Convolution and inner-product FLOPs (2 per multiply-add) per image of a forward that stops
/// at the deepest of `taps` (all layers when `taps` is empty), counted from the layer shapes.
/// Element-wise layers, pooling and LRN are not counted.
pub fn flops(model: &Model, taps: &[&str]) -> Result<u64, EngineError> {
    let net = &model.net;
    let shapes = net
        .blob_shapes()
        .map_err(|e| EngineError::Invalid { model: model.name.clone(), message: e.to_string() })?;
    let mut last = if taps.is_empty() { net.layers.len().saturating_sub(1) } else { 0 };
    for &t in taps {
        let tap = shapes.resolve_tap(net, t).map_err(|_| EngineError::UnknownTap {
            model: model.name.clone(),
            name: t.to_owned(),
            valid: shapes.tap_names().join(", "),
        })?;
        last = last.max(tap.after_layer);
    }
    let mut total = 0u64;
    for (i, layer) in net.layers.iter().enumerate().take(last + 1) {
        let (Some(inp), Some(out)) = (
            shapes.layer_inputs.get(i).and_then(|v| v.first()),
            shapes.layer_outputs.get(i).and_then(|v| v.first()),
        ) else {
            continue;
        };
        total += match &layer.kind {
            dejavu_net::LayerKind::Convolution(p) => {
                2 * (out.len() * (inp.c / p.group.max(1)) * p.kernel_h * p.kernel_w) as u64
            }
            dejavu_net::LayerKind::InnerProduct(p) => 2 * (inp.len() * p.num_output) as u64,
            _ => 0,
        };
    }
    Ok(total)
}

/// The `k` largest values of `scores` as `(index, value)`, largest first (NaN sorts last).
pub fn top_k(scores: &[f32], k: usize) -> Vec<(usize, f32)> {
    let mut idx: Vec<(usize, f32)> = scores.iter().copied().enumerate().collect();
    idx.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    idx.retain(|(_, v)| !v.is_nan());
    idx.truncate(k);
    idx
}
