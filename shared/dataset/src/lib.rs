//! # dejavu-dataset
//!
//! Place-recognition datasets as files on disk, and nothing that computes on them: the dataset
//! [`manifest`] (the generic TOML format of `docs/MANIFEST.md`, the shipped ones in
//! `configs/datasets/`), the [`traversal`] listing of an image folder (file-name order, frame
//! numbering checked), the [`groundtruth`] readers (pairs / lists files, MATLAB v5 matrices,
//! same-index with a frame tolerance) and the opened [`Dataset`] that ties them together.
//!
//! The ground truth is part of this crate, not of the evaluation, because opening a dataset
//! checks it against the traversals' image counts: a camera-ingest process streaming a
//! manifest's traversals (`dejavu-ingest`, `source.manifest`) refuses a dataset whose frames
//! would not line up with the truth that later scores them, without pulling in the descriptor
//! engine, the index and the plotting that `dejavu-eval` needs. Scoring (the matching protocol,
//! PR curves, AP, recall@K) is `dejavu-eval`'s.
#![warn(missing_docs)]

pub mod dataset;
pub mod error;
pub mod groundtruth;
pub mod manifest;
pub mod traversal;

pub use dataset::Dataset;
pub use error::{DatasetError, Result};
pub use groundtruth::GroundTruth;
pub use manifest::{DATA_ROOT_ENV, Kind, Manifest, resolve_data_root};
pub use traversal::{IMAGE_EXTENSIONS, list_images};
