//! An opened dataset: the manifest's image folders listed (file-name order, numbering checked),
//! and its ground truth read and checked against the image counts.

use std::path::{Path, PathBuf};

use crate::error::{EvalError, Result};
use crate::groundtruth::GroundTruth;
use crate::manifest::{GroundTruthSource, Kind, Layout, Manifest, Stride};

/// File extensions read as images (case-insensitive).
pub const IMAGE_EXTENSIONS: [&str; 6] = ["jpg", "jpeg", "png", "ppm", "pgm", "pnm"];

#[derive(Clone, Debug)]
pub struct Dataset {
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
            return Err(EvalError::Manifest {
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

fn select(v: Vec<PathBuf>, s: Stride) -> Vec<PathBuf> {
    if s == Stride::ALL {
        return v;
    }
    v.into_iter().enumerate().filter(|(i, _)| s.map(*i).is_some()).map(|(_, p)| p).collect()
}

/// The image files of `dir` in file-name order. Fails on a missing or empty folder, and when the
/// file names carry frame numbers with a gap (a missing frame would silently shift every later
/// index of the ground truth).
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let bad = |message: String| EvalError::Images { path: dir.to_path_buf(), message };
    let entries =
        std::fs::read_dir(dir).map_err(|e| bad(format!("cannot read the image folder: {e}")))?;
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| bad(format!("cannot list the folder: {e}")))?;
        let path = entry.path();
        let is_image = path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| IMAGE_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)));
        if is_image && path.is_file() {
            files.push(path);
        }
    }
    if files.is_empty() {
        return Err(bad(format!("no images ({}) in the folder", IMAGE_EXTENSIONS.join(", "))));
    }
    files.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
    check_numbering(&files).map_err(bad)?;
    Ok(files)
}

/// The last run of digits in a file stem.
fn frame_number(p: &Path) -> Option<u64> {
    let stem = p.file_stem()?.to_str()?;
    let end = stem.rfind(|c: char| c.is_ascii_digit())? + 1;
    let start = stem[..end].rfind(|c: char| !c.is_ascii_digit()).map_or(0, |i| i + 1);
    stem.get(start..end)?.parse().ok()
}

/// When every file name has a frame number, the numbers must be consecutive.
fn check_numbering(files: &[PathBuf]) -> std::result::Result<(), String> {
    let numbers: Option<Vec<u64>> = files.iter().map(|p| frame_number(p)).collect();
    let Some(numbers) = numbers else { return Ok(()) };
    for (w, pair) in numbers.windows(2).zip(files.windows(2)) {
        let ([a, b], [fa, fb]) = (w, pair) else { continue };
        if *b != a + 1 {
            let name = |p: &PathBuf| {
                p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
            };
            return Err(if b > a {
                format!(
                    "frame {} is missing (files go from {} to {}): every later ground-truth index would shift; \
                     restore the file or renumber the sequence",
                    a + 1,
                    name(fa),
                    name(fb)
                )
            } else {
                format!("frame number {b} of {} repeats or goes back after {}", name(fb), name(fa))
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_numbers() {
        assert_eq!(frame_number(Path::new("a/outdoor_kennedylong_000460.png")), Some(460));
        assert_eq!(frame_number(Path::new("Image007.jpg")), Some(7));
        assert_eq!(frame_number(Path::new("x12y.jpg")), Some(12));
        assert_eq!(frame_number(Path::new("left.jpg")), None);
    }

    #[test]
    fn gaps_are_reported() {
        let f = |v: &[&str]| v.iter().map(PathBuf::from).collect::<Vec<_>>();
        assert!(check_numbering(&f(&["a0.png", "a1.png", "a2.png"])).is_ok());
        assert!(check_numbering(&f(&["x.png", "a1.png", "a3.png"])).is_ok());
        let e = check_numbering(&f(&["a0.png", "a1.png", "a3.png"])).expect_err("gap");
        assert!(
            e.contains("frame 2 is missing") && e.contains("a1.png") && e.contains("a3.png"),
            "{e}"
        );
        assert!(check_numbering(&f(&["a01.png", "a1.png"])).is_err());
    }
}
