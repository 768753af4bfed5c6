//! An opened dataset: the manifest's image folders listed (file-name order, numbering checked),
//! and its ground truth read and checked against the image counts.

use std::path::PathBuf;

use crate::error::{DatasetError, Result};
use crate::groundtruth::GroundTruth;
use crate::manifest::{GroundTruthSource, Kind, Layout, Manifest, Stride};
use crate::traversal::list_images;

/// A dataset ready to evaluate or stream: its traversals' images, selected by the manifest's
/// stride, and the ground truth checked against their counts.
#[derive(Clone, Debug)]
pub struct Dataset {
    /// The manifest it was opened from.
    pub manifest: Manifest,
    /// Single-run: every frame; two-run: the query traversal.
    pub queries: Vec<PathBuf>,
    /// Two-run only: the reference traversal (empty for single-run: queries are their own references).
    pub references: Vec<PathBuf>,
    /// Ground truth at tolerance 0 (see [`GroundTruth::with_tolerance`]).
    pub truth: GroundTruth,
}

impl Dataset {
    /// Lists the images and reads the ground truth.
    pub fn open(manifest: &Manifest) -> Result<Dataset> {
        let (kind, queries, references) = match &manifest.layout {
            Layout::SingleRun { images, .. } => (Kind::SingleRun, list_images(images)?, Vec::new()),
            Layout::TwoRun { reference, query } => {
                (Kind::TwoRun, list_images(query)?, list_images(reference)?)
            }
        };
        let n_refs_full = if kind == Kind::SingleRun { queries.len() } else { references.len() };
        let truth = match &manifest.ground_truth {
            GroundTruthSource::SameIndex => {
                GroundTruth::same_index(queries.len(), references.len())
            }
            GroundTruthSource::File { path, format, mat_variable } => GroundTruth::load_file(
                path,
                *format,
                mat_variable.as_deref(),
                kind,
                queries.len(),
                n_refs_full,
            )?,
        };
        let truth = truth.select(manifest.gt_select);
        let queries = select(queries, manifest.images_select);
        let references = select(references, manifest.images_select);
        let n_refs = if kind == Kind::SingleRun { queries.len() } else { references.len() };
        if truth.n_queries() != queries.len() || truth.n_refs != n_refs {
            return Err(DatasetError::Manifest {
                path: manifest.path.clone(),
                message: format!(
                    "after image_stride/gt_stride selection the ground truth is {}x{} but there are {} quer{} and {n_refs} reference{}",
                    truth.n_queries(),
                    truth.n_refs,
                    queries.len(),
                    if queries.len() == 1 { "y" } else { "ies" },
                    if n_refs == 1 { "" } else { "s" },
                ),
            });
        }
        Ok(Dataset { manifest: manifest.clone(), queries, references, truth })
    }

    /// Whether loops are sought inside one run or between two.
    pub fn kind(&self) -> Kind {
        match self.manifest.layout {
            Layout::SingleRun { .. } => Kind::SingleRun,
            Layout::TwoRun { .. } => Kind::TwoRun,
        }
    }

    /// The references: the queries themselves for a single run.
    pub fn reference_images(&self) -> &[PathBuf] {
        if self.kind() == Kind::SingleRun { &self.queries } else { &self.references }
    }
}

/// The items `s` selects, in order.
fn select(v: Vec<PathBuf>, s: Stride) -> Vec<PathBuf> {
    if s == Stride::ALL {
        return v;
    }
    v.into_iter().enumerate().filter(|(i, _)| s.map(*i).is_some()).map(|(_, p)| p).collect()
}
