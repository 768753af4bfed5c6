//! Dataset manifests: small TOML files that describe a loop-closure or place-recognition dataset
//! so that any user dataset can be evaluated without code. The format is documented in
//! `docs/MANIFEST.md`; the shipped ones are in `configs/datasets/`.
//!
//! ```toml
//! name = "my_run"
//! kind = "single-run"        # loops inside one sequence
//! images = "frames"          # folder; images in file-name order; paths relative to this file
//! ground_truth = "pairs.txt" # lines "i j" (0-based, i later than j), '#' starts a comment
//! exclude_recent = 100       # frames just before i that may not be matched
//! ```
//!
//! Optional keys (extensions): `data_dir`, `pairing`, `tolerance`, `extra_tolerances`,
//! `ground_truth_format`, `mat_variable`, `image_stride`, `image_offset`, `gt_stride`,
//! `gt_offset`, `description`.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::error::{DatasetError, Result};

/// Environment variable naming the data root when `--data-root` is not given.
pub const DATA_ROOT_ENV: &str = "DEJAVU_DATA_ROOT";

/// Which frames a query is matched against (`kind` in the manifest).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Kind {
    /// Loops inside one sequence: query i is matched against frames earlier than i - exclude_recent.
    SingleRun,
    /// Queries of one traversal matched against all frames of a reference traversal.
    TwoRun,
}

/// How the ground-truth file is read (detected from the file when not given).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GtFormat {
    /// Lines `i j` (single-run: i later than j; two-run: `q r`), `#` starts a comment.
    Pairs,
    /// Lines `q: r1 r2 ...` (every true reference of query q), `#` starts a comment.
    Lists,
    /// A MATLAB v5 MAT-file holding a 0/1 matrix, rows = queries, columns = references.
    Mat,
    /// No file: query q matches reference q (two-run, frame-aligned traversals).
    SameIndex,
}

/// The manifest exactly as written (unknown keys are an error).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawManifest {
    name: String,
    kind: Kind,
    images: Option<String>,
    reference: Option<String>,
    query: Option<String>,
    ground_truth: String,
    exclude_recent: Option<usize>,
    data_dir: Option<String>,
    pairing: Option<String>,
    tolerance: Option<usize>,
    extra_tolerances: Option<Vec<usize>>,
    ground_truth_format: Option<GtFormat>,
    mat_variable: Option<String>,
    image_stride: Option<usize>,
    image_offset: Option<usize>,
    gt_stride: Option<usize>,
    gt_offset: Option<usize>,
    #[allow(dead_code)]
    description: Option<String>,
}

/// Where the images of a dataset are and how they are compared.
#[derive(Clone, Debug, PartialEq)]
pub enum Layout {
    /// One traversal whose frames are both queries and references.
    SingleRun {
        /// The image folder.
        images: PathBuf,
        /// Frames just before a query that may not be matched to it.
        exclude_recent: usize,
    },
    /// A reference traversal and a query traversal of the same route.
    TwoRun {
        /// The reference traversal's image folder.
        reference: PathBuf,
        /// The query traversal's image folder.
        query: PathBuf,
    },
}

/// Keep every `stride`-th item starting at `offset` (New College / City Centre interleave the
/// two cameras: stride 2, offset 0 or 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Stride {
    /// Keep one item in this many (at least 1).
    pub stride: usize,
    /// Index of the first item kept.
    pub offset: usize,
}

impl Stride {
    /// Every item.
    pub const ALL: Stride = Stride { stride: 1, offset: 0 };

    /// The selected position of original index `i`, if `i` is selected.
    pub fn map(&self, i: usize) -> Option<usize> {
        if i < self.offset || !(i - self.offset).is_multiple_of(self.stride) {
            return None;
        }
        Some((i - self.offset) / self.stride)
    }

    /// How many of `n` items are selected.
    pub fn count(&self, n: usize) -> usize {
        if n <= self.offset { 0 } else { (n - self.offset).div_ceil(self.stride) }
    }
}

/// Where the ground truth comes from.
#[derive(Clone, Debug, PartialEq)]
pub enum GroundTruthSource {
    /// A ground-truth file.
    File {
        /// The file, resolved.
        path: PathBuf,
        /// Its format, `None` to detect it from the file.
        format: Option<GtFormat>,
        /// The MAT-file variable to read (`None`: the only or first 2-D matrix).
        mat_variable: Option<String>,
    },
    /// No file: query q matches reference q.
    SameIndex,
}

/// A parsed and path-resolved manifest. Nothing is read from the dataset yet: see
/// [`crate::Dataset::open`].
#[derive(Clone, Debug, PartialEq)]
pub struct Manifest {
    /// The manifest file itself.
    pub path: PathBuf,
    /// The dataset's name in reports.
    pub name: String,
    /// Label of this pairing in reports (`day_left->day_right`, `single-run`).
    pub pairing: String,
    /// The image folders and how they are compared.
    pub layout: Layout,
    /// Where the ground truth comes from.
    pub ground_truth: GroundTruthSource,
    /// A match within `tolerance` frames of a true reference counts as correct.
    pub tolerance: usize,
    /// Further tolerances reported beside the main one (each its own pairing row).
    pub extra_tolerances: Vec<usize>,
    /// Which images of each folder are used (`image_stride`, `image_offset`).
    pub images_select: Stride,
    /// Which rows and columns of the ground truth are used (`gt_stride`, `gt_offset`).
    pub gt_select: Stride,
}

impl Manifest {
    /// Reads and checks a manifest. Relative paths resolve against `data_root/data_dir` when the
    /// manifest has `data_dir`, else against the manifest's own folder.
    pub fn load(path: &Path, data_root: Option<&Path>) -> Result<Manifest> {
        let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
        Self::parse(&text, path, data_root)
    }

    /// As [`Manifest::load`] from text already read; `path` names the file in errors and anchors
    /// relative paths.
    pub fn parse(text: &str, path: &Path, data_root: Option<&Path>) -> Result<Manifest> {
        let bad = |message: String| DatasetError::Manifest { path: path.to_path_buf(), message };
        let raw: RawManifest =
            toml::from_str(text).map_err(|e| bad(e.to_string().trim_end().to_string()))?;
        if raw.name.trim().is_empty() {
            return Err(bad("key `name` is empty".into()));
        }
        let base = match &raw.data_dir {
            Some(dir) => {
                let Some(root) = data_root else {
                    return Err(bad(format!(
                        "key `data_dir` = {dir:?} resolves against the data root, but there is none: pass \
                         --data-root DIR or set {DATA_ROOT_ENV} (default ../shared/datasets when it exists)"
                    )));
                };
                root.join(dir)
            }
            None => path.parent().map(Path::to_path_buf).unwrap_or_default(),
        };
        let resolve = |p: &str| -> PathBuf {
            let p = Path::new(p);
            if p.is_absolute() { p.to_path_buf() } else { base.join(p) }
        };
        let forbid = |key: &str, present: bool, kind: &str| -> Result<()> {
            if present {
                Err(bad(format!("key `{key}` is not used by kind = \"{kind}\"")))
            } else {
                Ok(())
            }
        };
        let (layout, default_pairing) = match raw.kind {
            Kind::SingleRun => {
                forbid("reference", raw.reference.is_some(), "single-run")?;
                forbid("query", raw.query.is_some(), "single-run")?;
                let Some(images) = &raw.images else {
                    return Err(bad("key `images` is required for kind = \"single-run\"".into()));
                };
                let Some(exclude_recent) = raw.exclude_recent else {
                    return Err(bad(
                        "key `exclude_recent` is required for kind = \"single-run\"".into()
                    ));
                };
                (
                    Layout::SingleRun { images: resolve(images), exclude_recent },
                    "single-run".to_string(),
                )
            }
            Kind::TwoRun => {
                forbid("images", raw.images.is_some(), "two-run")?;
                forbid("exclude_recent", raw.exclude_recent.is_some(), "two-run")?;
                let Some(reference) = &raw.reference else {
                    return Err(bad("key `reference` is required for kind = \"two-run\"".into()));
                };
                let Some(query) = &raw.query else {
                    return Err(bad("key `query` is required for kind = \"two-run\"".into()));
                };
                let label = |p: &str| {
                    Path::new(p)
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_else(|| p.to_string())
                };
                let pairing = format!("{}->{}", label(reference), label(query));
                (Layout::TwoRun { reference: resolve(reference), query: resolve(query) }, pairing)
            }
        };
        let ground_truth = if raw.ground_truth == "same-index"
            || raw.ground_truth_format == Some(GtFormat::SameIndex)
        {
            if raw.kind != Kind::TwoRun {
                return Err(bad("ground_truth = \"same-index\" needs kind = \"two-run\"".into()));
            }
            GroundTruthSource::SameIndex
        } else {
            if raw.ground_truth.trim().is_empty() {
                return Err(bad("key `ground_truth` is empty".into()));
            }
            GroundTruthSource::File {
                path: resolve(&raw.ground_truth),
                format: raw.ground_truth_format,
                mat_variable: raw.mat_variable.clone(),
            }
        };
        if raw.mat_variable.is_some() && !matches!(&ground_truth, GroundTruthSource::File { .. }) {
            return Err(bad("key `mat_variable` needs a MAT-file ground_truth".into()));
        }
        let stride = |key: &str, s: Option<usize>, o: Option<usize>| -> Result<Stride> {
            let stride = s.unwrap_or(1);
            if stride == 0 {
                return Err(bad(format!("key `{key}` must be at least 1")));
            }
            Ok(Stride { stride, offset: o.unwrap_or(0) })
        };
        let pairing = raw.pairing.clone().unwrap_or(default_pairing);
        if pairing.contains([',', '\n', '"']) {
            return Err(bad(format!(
                "key `pairing` = {pairing:?} may not contain commas, quotes or newlines"
            )));
        }
        if raw.name.contains([',', '\n', '"']) {
            return Err(bad(format!(
                "key `name` = {:?} may not contain commas, quotes or newlines",
                raw.name
            )));
        }
        Ok(Manifest {
            path: path.to_path_buf(),
            name: raw.name.clone(),
            pairing,
            layout,
            ground_truth,
            tolerance: raw.tolerance.unwrap_or(0),
            extra_tolerances: raw.extra_tolerances.clone().unwrap_or_default(),
            images_select: stride("image_stride", raw.image_stride, raw.image_offset)?,
            gt_select: stride("gt_stride", raw.gt_stride, raw.gt_offset)?,
        })
    }

    /// The pairing label for a tolerance: the plain label when the dataset has no tolerance at
    /// all, else `<label> tol<N>`.
    pub fn pairing_label(&self, tolerance: usize) -> String {
        if tolerance == 0 && self.tolerance == 0 && self.extra_tolerances.is_empty() {
            self.pairing.clone()
        } else {
            format!("{} tol{tolerance}", self.pairing)
        }
    }
}

/// The data root: the flag, else `$DEJAVU_DATA_ROOT`, else the first `../shared/datasets` found
/// from the current directory upwards.
pub fn resolve_data_root(flag: Option<&Path>) -> Option<PathBuf> {
    if let Some(p) = flag {
        return Some(p.to_path_buf());
    }
    if let Some(p) = std::env::var_os(DATA_ROOT_ENV) {
        return Some(PathBuf::from(p));
    }
    let cwd = std::env::current_dir().ok()?;
    cwd.ancestors().map(|a| a.join("../shared/datasets")).find(|p| p.is_dir())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Manifest> {
        Manifest::parse(text, Path::new("/m/set.toml"), Some(Path::new("/data")))
    }

    #[test]
    fn single_run_from_the_issue() {
        let m = parse(
            "name = \"my_run\"\nkind = \"single-run\"\nimages = \"frames\"\nground_truth = \"pairs.txt\"\nexclude_recent = 100\n",
        )
        .expect("valid");
        assert_eq!(m.layout, Layout::SingleRun { images: "/m/frames".into(), exclude_recent: 100 });
        assert_eq!(
            m.ground_truth,
            GroundTruthSource::File {
                path: "/m/pairs.txt".into(),
                format: None,
                mat_variable: None
            }
        );
        assert_eq!(m.pairing, "single-run");
        assert_eq!(m.pairing_label(0), "single-run");
    }

    #[test]
    fn two_run_with_data_dir_and_tolerance() {
        let m = parse(
            "name = \"gp\"\nkind = \"two-run\"\ndata_dir = \"gp\"\nreference = \"day\"\nquery = \"night\"\n\
             ground_truth = \"same-index\"\ntolerance = 2\nextra_tolerances = [3]\n",
        )
        .expect("valid");
        assert_eq!(
            m.layout,
            Layout::TwoRun { reference: "/data/gp/day".into(), query: "/data/gp/night".into() }
        );
        assert_eq!(m.ground_truth, GroundTruthSource::SameIndex);
        assert_eq!(m.pairing_label(2), "day->night tol2");
        assert_eq!(m.pairing_label(3), "day->night tol3");
    }

    #[test]
    fn unknown_key_is_named() {
        let e = parse("name = \"x\"\nkind = \"two-run\"\nreference = \"a\"\nquery = \"b\"\nground_truth = \"g\"\nexlude = 3\n")
            .expect_err("unknown key");
        let msg = e.to_string();
        assert!(msg.contains("/m/set.toml") && msg.contains("exlude"), "{msg}");
    }

    #[test]
    fn missing_and_misplaced_keys_are_named() {
        let e =
            parse("name = \"x\"\nkind = \"single-run\"\nimages = \"f\"\nground_truth = \"g\"\n")
                .expect_err("missing");
        assert!(e.to_string().contains("exclude_recent"), "{e}");
        let e = parse("name = \"x\"\nkind = \"two-run\"\nquery = \"q\"\nground_truth = \"g\"\n")
            .expect_err("missing");
        assert!(e.to_string().contains("reference"), "{e}");
        let e = parse("name = \"x\"\nkind = \"single-run\"\nimages = \"f\"\nquery = \"q\"\nground_truth = \"g\"\nexclude_recent = 1\n")
            .expect_err("misplaced");
        assert!(e.to_string().contains("`query`"), "{e}");
        let e = parse("name = \"x\"\nkind = \"loop\"\nimages = \"f\"\nground_truth = \"g\"\n")
            .expect_err("bad kind");
        assert!(e.to_string().contains("kind") || e.to_string().contains("loop"), "{e}");
        let e = parse("name = \"x\"\nkind = \"single-run\"\nimages = \"f\"\nground_truth = \"same-index\"\nexclude_recent = 1\n")
            .expect_err("same-index single run");
        assert!(e.to_string().contains("same-index"), "{e}");
        let e = parse("name = \"x\nkind = 3").expect_err("not toml");
        assert!(e.to_string().contains("/m/set.toml"), "{e}");
    }

    #[test]
    fn data_dir_without_root_is_an_error() {
        let e = Manifest::parse(
            "name = \"x\"\nkind = \"two-run\"\ndata_dir = \"d\"\nreference = \"a\"\nquery = \"b\"\nground_truth = \"same-index\"\n",
            Path::new("m.toml"),
            None,
        )
        .expect_err("no root");
        assert!(e.to_string().contains("--data-root"), "{e}");
    }

    #[test]
    fn stride_maps_interleaved_indices() {
        let odd = Stride { stride: 2, offset: 1 };
        assert_eq!(odd.map(0), None);
        assert_eq!(odd.map(1), Some(0));
        assert_eq!(odd.map(5), Some(2));
        assert_eq!(odd.count(2146), 1073);
        assert_eq!(Stride { stride: 2, offset: 0 }.count(5), 3);
        assert_eq!(Stride::ALL.count(7), 7);
    }
}
