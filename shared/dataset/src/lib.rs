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
pub use traversal::{
    IMAGE_EXTENSIONS, NumberingBreak, frame_number, list_images, numbering_breaks, sorted_images,
};

/// What the workspace's test binaries share (those of the dataset, eval, engine, engine-wgpu,
/// image and handcrafted crates and the integration tests); not part of the API.
#[doc(hidden)]
pub mod test_support {
    /// A requirement of the calling test that is missing here (data under `../shared`, a GPU
    /// adapter): under `DEJAVU_REQUIRE_DATA=1` (CI, which has both) the test fails naming it;
    /// otherwise this prints a `SKIP:` line and the caller returns.
    pub fn missing(what: &str) {
        if std::env::var("DEJAVU_REQUIRE_DATA").as_deref() == Ok("1") {
            panic!("DEJAVU_REQUIRE_DATA=1 and this test's requirement is missing: {what}");
        }
        println!("SKIP: {what} (DEJAVU_REQUIRE_DATA=1 makes this a failure)");
    }
}
