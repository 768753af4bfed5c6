//! Compact descriptors in the evaluation: a `dejavu-projection` [`Projection`] applied to the
//! cached full descriptors of its layer before matching (`dejavu eval --projection FILE`), and
//! the cached descriptors of a training image set (`dejavu train-projection`).

use std::path::PathBuf;

use dejavu_projection::Projection;

use crate::cache::Cache;
use crate::error::{EvalError, Result};
use crate::protocol::DescriptorMatrix;
use crate::run::{self, Describer};

/// Refuses, before any work, a projection none of the describers can take: each CNN describer
/// must be of the projection's model and evaluate its layer (hand-crafted describers are
/// refused: a projection is trained on one model's layer).
pub fn check_describers(
    p: &Projection,
    source: &str,
    describers: &[Box<dyn Describer>],
) -> Result<()> {
    let err = |message: String| EvalError::Descriptors {
        what: format!("--projection {source}"),
        message,
    };
    for d in describers {
        let model = d.model();
        if model.is_empty() {
            return Err(err(format!(
                "applies to {} {} descriptors, not to {}",
                p.meta().model,
                p.meta().layer,
                d.descriptor()
            )));
        }
        if model != p.meta().model {
            return Err(err(format!(
                "trained for model '{}', but --model is '{model}'",
                p.meta().model
            )));
        }
        if !d.layers().iter().any(|l| l == &p.meta().layer) {
            return Err(err(format!(
                "trained for layer '{}', which --layers ({}) does not include",
                p.meta().layer,
                d.layers().join(",")
            )));
        }
    }
    Ok(())
}

/// `m` projected when `p` is the projection of `model`'s `layer`, else `m` unchanged.
pub fn project(
    p: Option<&Projection>,
    model: &str,
    layer: &str,
    m: DescriptorMatrix,
) -> Result<DescriptorMatrix> {
    let Some(p) = p.filter(|p| p.meta().model == model && p.meta().layer == layer) else {
        return Ok(m);
    };
    let err = |e: dejavu_projection::ProjectionError| EvalError::Descriptors {
        what: format!("projection {} on {model} {layer}", p.id()),
        message: e.to_string(),
    };
    p.check(model, layer, m.ncols(), "the cached descriptors").map_err(err)?;
    let data = p.apply_batch(&crate::protocol::values(&m)).map_err(err)?;
    DescriptorMatrix::from_shape_vec((m.nrows(), p.out_dim()), data).map_err(|e| {
        EvalError::Descriptors {
            what: format!("projection {} on {model} {layer}", p.id()),
            message: e.to_string(),
        }
    })
}

/// The descriptors of `layer` for `images` (in order), from the descriptor cache, extracting
/// and caching them first when absent: the same entries `dejavu eval` reads and writes.
pub fn cached_descriptors(
    describer: &mut dyn Describer,
    images: &[PathBuf],
    layer: &str,
    label: &str,
    cache: &Cache,
    progress: bool,
) -> Result<DescriptorMatrix> {
    let opts = run::Options {
        cache: cache.clone(),
        tolerance: None,
        lighting: false,
        progress,
        matchers: Vec::new(),
        sequence: Default::default(),
        engine: Default::default(),
        speed: false,
        keyframes: dejavu_sequence::KeyframeRule::Off,
        decisions: false,
    };
    let keys = run::ensure_cached(describer, images, None, label, &opts)?;
    Ok(run::load(&opts, &describer.cache_id(), layer, "", &keys)?.matrix)
}
