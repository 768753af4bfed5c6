//! # dejavu-eval
//!
//! Offline evaluation of place recognition, reproducing the protocol of Hou, Zhang & Zhou (ICIA
//! 2015): dataset [`manifest`]s (the generic TOML format of `docs/MANIFEST.md`), their
//! [`dataset`] listing and [`groundtruth`] (pairs / lists files, MATLAB v5 matrices, same-index
//! with a frame tolerance), the matching [`protocol`] (exact nearest neighbour on L2-normalised
//! descriptors through `dejavu-index`), the [`metrics`] (PR curve, non-interpolated AP, recall
//! at 100 % precision, recall@K), the on-disk descriptor [`cache`], compact descriptors through a
//! trained [`projection`], [`plot`]s and [`report`]s.
//! The algorithm and its definitions are in `docs/algorithms/evaluation.md`.

pub mod cache;
pub mod dataset;
pub mod describers;
pub mod error;
pub mod groundtruth;
pub mod manifest;
pub mod metrics;
pub mod output;
pub mod plot;
pub mod projection;
pub mod protocol;
pub mod report;
pub mod run;
pub mod sequence;

pub use dataset::Dataset;
pub use error::{EvalError, Result};
pub use groundtruth::GroundTruth;
pub use manifest::{Kind, Manifest, resolve_data_root};
pub use metrics::PrCurve;
pub use protocol::{DescriptorMatrix, Scores};
pub use report::ResultRow;
