//! The CPU backend: a network planned once into a list of fused steps over preallocated
//! buffers, run on a rayon pool of its own.
//!
//! Planning (`plan`, in [`CpuBackend::new`]):
//! - every blob gets a view `(buffer, channel offset)`; a Concat whose inputs are produced only
//!   for it gets them written straight into its own buffer (no copy);
//! - BatchNorm and Scale that follow a convolution or inner product in place are folded into its
//!   weights and bias, and a following in-place (leaky) ReLU is fused into its output pass;
//! - in-place Dropout is dropped; buffers are allocated once per batch size and reused, and
//!   blobs whose lifetimes do not overlap share one (taps are copied out when complete).
//!
//! Running (`run`): a batch of two or more images is split across the rayon pool's threads image by
//! image (each convolution single-threaded, one scratch per thread); a single image runs layer
//! by layer, each step split into bands of rows (or channels) across the caller and helper
//! threads that spin between steps ([`spin`]).
//! A forward runs no step past the one that completes the deepest requested tap.

pub mod conv;
pub mod lrn;
pub mod matmul;
pub mod ops;
mod plan;
pub mod pool;
mod run;
pub mod simd;
pub mod spin;

use std::collections::HashMap;

use dejavu_net::{BlobShapes, Model, NetDef};

use crate::{Backend, EngineError};
use plan::{BlobView, Plan, Step, invalid, invalid_name};
use spin::SpinPool;

/// The CPU backend (im2col + GEMM convolutions, see the module docs).
pub struct CpuBackend {
    model: String,
    net: NetDef,
    shapes: BlobShapes,
    threads: usize,
    pool: rayon::ThreadPool,
    /// Runs the parallel parts of batch-1 steps (helpers that spin between steps).
    spin: SpinPool,
    blobs: Vec<BlobView>,
    /// Blob name -> blob id, as of the end of the network.
    blob_ids: HashMap<String, usize>,
    steps: Vec<Step>,
    /// Per net layer: how many steps must run for its output to be complete.
    run_until: Vec<usize>,
    /// Per net layer: whether the state right after it exists (false when fused with a later
    /// layer that writes the same blob).
    observable: Vec<bool>,
    buf_len: Vec<usize>,
    buffers: Vec<Vec<f32>>,
    scratch: Vec<Vec<f32>>,
    scratch_len: usize,
    batch: usize,
    input: usize,
}

impl CpuBackend {
    /// Plans `model` for `threads` worker threads (0: one per core).
    pub fn new(model: &Model, threads: usize) -> Result<Self, EngineError> {
        let threads = if threads == 0 {
            std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
        } else {
            threads
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("dejavu-cpu-{i}"))
            .build()
            .map_err(|e| EngineError::Backend {
                backend: "cpu".into(),
                message: format!("cannot start {threads} threads: {e}"),
            })?;
        let spin = SpinPool::new(threads).map_err(|e| EngineError::Backend {
            backend: "cpu".into(),
            message: format!("cannot start {threads} threads: {e}"),
        })?;
        let shapes = model.net.blob_shapes().map_err(|e| invalid(model, e.to_string()))?;
        let plan = Plan::new(model, &shapes)?;
        let scratch_len = plan.scratch_len(threads);
        Ok(Self {
            model: model.name.clone(),
            net: model.net.clone(),
            shapes,
            threads,
            pool,
            spin,
            buffers: vec![Vec::new(); plan.buf_len.len()],
            blobs: plan.blobs,
            blob_ids: plan.blob_ids,
            steps: plan.steps,
            run_until: plan.run_until,
            observable: plan.observable,
            buf_len: plan.buf_len,
            scratch: (0..threads).map(|_| vec![0.0; scratch_len]).collect(),
            scratch_len,
            batch: 0,
            input: plan.input,
        })
    }

    /// Worker threads of this backend's pool.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Number of planned steps (after fusion), for diagnostics.
    pub fn step_count(&self) -> usize {
        self.steps.len()
    }

    /// Number of activation buffers the plan allocates (blobs with disjoint lifetimes share
    /// one), for diagnostics.
    pub fn buffer_count(&self) -> usize {
        self.buf_len.len()
    }

    /// How many planned steps a forward for these taps runs.
    pub fn steps_for(&self, taps: &[&str]) -> Result<usize, EngineError> {
        Ok(self.resolve(taps)?.1)
    }

    /// Convolution and inner-product FLOPs (2 per multiply-add) per image for these taps.
    pub fn flops_per_image(&self, taps: &[&str]) -> Result<u64, EngineError> {
        let (_, n) = self.resolve(taps)?;
        Ok(self.steps.iter().take(n).map(Step::flops).sum())
    }

    /// Resolves taps to (blob id, steps that complete it) and the number of steps to run.
    fn resolve(&self, taps: &[&str]) -> Result<(Vec<(usize, usize)>, usize), EngineError> {
        let mut ids = Vec::with_capacity(taps.len());
        let mut steps = 0;
        for &name in taps {
            let tap =
                self.shapes.resolve_tap(&self.net, name).map_err(|_| EngineError::UnknownTap {
                    model: self.model.clone(),
                    name: name.to_owned(),
                    valid: self.shapes.tap_names().join(", "),
                })?;
            if !self.observable.get(tap.after_layer).copied().unwrap_or(false) {
                return Err(EngineError::Invalid {
                    model: self.model.clone(),
                    message: format!(
                        "tap '{name}' is the state of blob '{}' inside a fused step (BatchNorm/Scale/ReLU folded into the layer before); tap the blob '{}' instead",
                        tap.blob, tap.blob
                    ),
                });
            }
            let Some(&id) = self.blob_ids.get(&tap.blob) else {
                return Err(invalid_name(
                    &self.model,
                    format!("tap '{name}': blob '{}' has no buffer", tap.blob),
                ));
            };
            let done = self.run_until.get(tap.after_layer).copied().unwrap_or(self.steps.len());
            ids.push((id, done));
            steps = steps.max(done);
        }
        Ok((ids, steps))
    }
}

impl Backend for CpuBackend {
    fn name(&self) -> String {
        format!("cpu ({} thread{})", self.threads, if self.threads == 1 { "" } else { "s" })
    }

    fn forward(
        &mut self,
        input: &[f32],
        batch: usize,
        taps: &[&str],
    ) -> Result<Vec<Vec<f32>>, EngineError> {
        self.forward_timed(input, batch, taps, None)
    }
}

impl CpuBackend {
    /// Runs one forward and returns, per planned step, its layer names, milliseconds for the
    /// whole batch and achieved GFLOP/s (profiling: `dejavu bench --profile`).
    pub fn profile_steps(
        &mut self,
        input: &[f32],
        batch: usize,
        taps: &[&str],
    ) -> Result<Vec<(String, f64, f64)>, EngineError> {
        let mut times = Vec::new();
        self.forward_timed(input, batch, taps, Some(&mut times))?;
        Ok(times
            .into_iter()
            .filter_map(|(i, ms)| {
                let st = self.steps.get(i)?;
                let names: Vec<&str> = st
                    .layers
                    .iter()
                    .filter_map(|&l| self.net.layers.get(l))
                    .map(|l| l.name.as_str())
                    .collect();
                let gf = st.flops() as f64 * batch as f64 / (ms * 1e6);
                Some((names.join("+"), ms, gf))
            })
            .collect())
    }
}
