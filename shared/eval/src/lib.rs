//! # dejavu-eval
//!
//! Offline evaluation of place recognition, reproducing the protocol of Hou, Zhang & Zhou (ICIA
//! 2015) on the datasets of `dejavu-dataset` (manifests, traversals, ground truth; the types
//! this crate's signatures take are re-exported here): the matching [`protocol`] (exact nearest
//! neighbour on L2-normalised descriptors through `dejavu-index`), the [`metrics`] (PR curve, non-interpolated AP, recall
//! at 100 % precision, recall@K), the on-disk descriptor [`cache`], compact descriptors through a
//! trained [`projection`], [`plot`]s, [`report`]s and the sequence matcher's [`decisions`], explained.
//! The algorithm and its definitions are in `docs/algorithms/evaluation.md`.
#![warn(missing_docs)]

pub mod cache;
pub mod decisions;
pub mod describers;
pub mod error;
pub mod metrics;
pub mod output;
pub mod plot;
pub mod projection;
pub mod protocol;
pub mod report;
pub mod run;
pub mod sequence;
pub mod speed_plot;

pub use dejavu_dataset::{Dataset, GroundTruth, Kind, Manifest};
pub use error::{EvalError, Result};
pub use metrics::PrCurve;
pub use protocol::{DescriptorMatrix, Scores};
pub use report::ResultRow;
