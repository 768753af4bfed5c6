//! What the extractor sets up before its first frame, and refuses if it can never work: the
//! configured layers against the model, the projection file, the main thread's CPUs. A refusal
//! is [`Permanent`]: exit status `EXIT_PERMANENT`, not retried by the supervisor.

use std::path::{Path, PathBuf};

use anyhow::Result;
use dejavu_config::Config;
use tracing::{info, warn};

/// An error no restart can fix: exit status `EXIT_PERMANENT`, not retried by the supervisor.
#[derive(Debug)]
pub(crate) struct Permanent(String);

impl std::fmt::Display for Permanent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Permanent {}

pub(crate) fn permanent(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::Error::new(Permanent(e.to_string()))
}

/// The descriptor size of each configured layer, refusing a layer the model lacks or one larger
/// than a descriptor sample can hold.
pub(crate) fn check_layers(cfg: &Config, model: &dejavu_net::Model) -> Result<Vec<usize>> {
    let shapes = model
        .net
        .blob_shapes()
        .map_err(|e| permanent(format!("model.name '{}': {e}", cfg.model.name)))?;
    let mut dims = Vec::new();
    for layer in &cfg.model.layers {
        let tap = shapes.resolve_tap(&model.net, layer).map_err(|e| {
            permanent(format!(
                "model.layers: '{layer}' is not a layer of model '{}': {e}",
                model.name
            ))
        })?;
        let dim = tap.shape.len();
        if dim > cfg.transport.max_descriptor_dim {
            return Err(permanent(format!(
                "transport.max_descriptor_dim = {} is below the {dim} values of layer '{layer}' \
                 (model.layers): raise it to at least {dim}",
                cfg.transport.max_descriptor_dim
            )));
        }
        dims.push(dim);
    }
    Ok(dims)
}

/// The `model.projection` file, loaded and checked against the model and the configured
/// layers: which of `model.layers` it projects, and the projection.
pub(crate) fn load_projection(
    cfg: &Config,
    model: &dejavu_net::Model,
    dims: &[usize],
) -> Result<Option<(usize, dejavu_projection::Projection)>> {
    let Some(path) = &cfg.model.projection else { return Ok(None) };
    let key = format!("model.projection = {}", path.display());
    let p =
        dejavu_projection::Projection::load(path).map_err(|e| permanent(format!("{key}: {e}")))?;
    let layer = &p.meta().layer;
    let Some(index) = cfg.model.layers.iter().position(|l| l == layer) else {
        return Err(permanent(format!(
            "{key}: projects layer '{layer}', which model.layers ({}) does not include",
            cfg.model.layers.join(", ")
        )));
    };
    p.check(&model.name, layer, dims[index], "model.name / model.layers")
        .map_err(|e| permanent(format!("{key}: {e}")))?;
    info!(
        id = p.id(),
        layer = %layer,
        from = p.input_dim(),
        to = p.out_dim(),
        kind = p.meta().kind.name(),
        "descriptors of this layer are projected"
    );
    Ok(Some((index, p)))
}

/// The repository's `models/` folder, found from the config file's folder (`configs/../models`).
pub(crate) fn repo_models(config: &Path) -> Vec<PathBuf> {
    let dir = config.parent().unwrap_or(Path::new("."));
    [dir.join("../models"), dir.join("models")].into_iter().filter(|p| p.is_dir()).collect()
}

/// Puts this thread, which waits for frames and runs its share of each forward pass, where the
/// layout says (else back on the CPUs the process started with, when the workers were pinned),
/// with the scheduler slice `cpu.extractor_slice_us` asks for.
pub(crate) fn place_main_thread(
    layout: &dejavu_config::CpuLayout,
    slice_us: u64,
    start_cpus: &[usize],
) -> Result<()> {
    if !layout.extractor.is_empty() {
        dejavu_sched::pin_current_thread("cpu.extractor", &layout.extractor)?;
    } else if !layout.extractor_workers.is_empty() {
        dejavu_sched::pin_current_thread("cpu.extractor", start_cpus)?;
    }
    if !layout.extractor.is_empty() {
        info!(cpus = ?layout.extractor, workers = ?layout.extractor_workers, "CPU layout of the extractor");
    }
    if slice_us > 0 {
        // A hint: the extractor runs without it (a kernel or sandbox that refuses it is logged).
        match dejavu_sched::set_current_slice("cpu.extractor_slice_us", slice_us) {
            Ok(dejavu_sched::Slice::Set(us)) => {
                info!(slice_us = us, "scheduler slice of the frame-receiving thread")
            }
            Ok(dejavu_sched::Slice::Ignored) => warn!(
                "cpu.extractor_slice_us = {slice_us}: this kernel keeps its own slice (Linux >= 6.12 takes it)"
            ),
            Err(e) => warn!("{e}; going on with the kernel's slice"),
        }
    }
    Ok(())
}
