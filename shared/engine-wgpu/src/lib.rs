//! # dejavu-engine-wgpu
//!
//! The wgpu backend of the engine: WGSL compute kernels for every layer type, weights uploaded
//! once, only tap blobs read back.
//!
//! - [`open_backend`] turns a [`BackendKind`] into a running [`Backend`]: the CPU backend of
//!   `dejavu-engine`, a hardware GPU, a hardware GPU if there is one (else the CPU), or a
//!   software Vulkan / GL adapter (Mesa lavapipe / llvmpipe, for tests).
//! - [`WgpuBackend`] runs a [`dejavu_net::Model`] with the kernels in `src/wgsl/`: convolution
//!   and inner product as a tiled implicit GEMM (64 x 64 tiles, 4 x 4 register blocks, 16-deep
//!   slices in workgroup memory) with bias, folded batch-norm / scale and leaky ReLU in the
//!   epilogue; grouped convolution; LRN across channels; max / average pooling with Caffe's
//!   windows; concat by writing each branch straight into its channel slice; softmax.
//! - Device limits are read, not assumed: weights larger than a storage binding are split by
//!   output rows, batches whose activations exceed a binding run as sub-batches.
//! - [`WgpuBackend::last_timings`] gives device timestamps (per layer, where the adapter has
//!   `TIMESTAMP_QUERY`) and the wall time of the last forward pass.
//!
//! See `docs/algorithms/gpu.md` for the design.

#![warn(missing_docs)]

mod backend;
mod device;
mod plan;

pub use backend::{GpuTimings, WgpuBackend};
pub use device::{AdapterChoice, hardware_available, list_adapters, probe};

use dejavu_engine::{Backend, BackendKind, CpuBackend, EngineError};
use dejavu_net::Model;

/// Errors of the wgpu backend (converted into [`EngineError::Backend`] at the trait boundary).
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter of the kind asked for.
    #[error("no {wanted} found; adapters seen: {found}")]
    NoAdapter {
        /// The kind asked for.
        wanted: &'static str,
        /// Every adapter seen.
        found: String,
    },
    /// The adapter exists but gives no device.
    #[error("adapter {adapter}: cannot open a device: {message}")]
    Device {
        /// The adapter.
        adapter: String,
        /// wgpu's message.
        message: String,
    },
    /// A wgpu operation failed (validation, mapping, polling).
    #[error("adapter {adapter}: {what}: {message}")]
    Wgpu {
        /// The adapter.
        adapter: String,
        /// What was being done.
        what: String,
        /// wgpu's message.
        message: String,
    },
    /// The network needs more than the device allows.
    #[error("adapter {adapter}: device limit: {message}")]
    Limit {
        /// The adapter.
        adapter: String,
        /// Which limit, and what was needed.
        message: String,
    },
}

impl From<GpuError> for EngineError {
    fn from(e: GpuError) -> Self {
        EngineError::Backend { backend: "wgpu".into(), message: e.to_string() }
    }
}

/// Opens the backend `kind` for `model`: `Cpu` -> [`CpuBackend`] with `threads` threads,
/// `Gpu` -> [`WgpuBackend`] on a hardware adapter (an error naming the adapters seen when there
/// is none), `Auto` -> a hardware GPU if present else the CPU backend, `Software` ->
/// [`WgpuBackend`] on a software adapter (lavapipe / llvmpipe; for tests, it is slow).
pub fn open_backend(
    kind: BackendKind,
    model: &Model,
    threads: usize,
) -> Result<Box<dyn Backend>, EngineError> {
    match kind {
        BackendKind::Cpu => Ok(Box::new(CpuBackend::new(model, threads)?)),
        BackendKind::Gpu => Ok(Box::new(WgpuBackend::new(model, AdapterChoice::Hardware)?)),
        BackendKind::Software => Ok(Box::new(WgpuBackend::new(model, AdapterChoice::Software)?)),
        BackendKind::Auto => match WgpuBackend::new(model, AdapterChoice::Hardware) {
            Ok(b) => Ok(Box::new(b)),
            Err(e) => {
                tracing::info!("backend auto: no usable hardware GPU ({e}); using the CPU backend");
                Ok(Box::new(CpuBackend::new(model, threads)?))
            }
        },
    }
}
