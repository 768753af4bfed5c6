//! # dejavu-index
//!
//! The map: descriptor records, the durable append-only map file, exact nearest-neighbour search
//! as a matrix product.
//!
//! - [`knn`] / [`knn_single_run`]: exact k-NN by Euclidean distance over row-major f32 matrices
//!   ([`MatRef`], also made from an `ndarray` [`ndarray::ArrayView2`]), batched as GEMM blocks (`gemm` crate) and spread over threads (rayon), with
//!   bounded memory; algorithm in `docs/algorithms/search.md`.
//! - [`Map`]: the in-memory map (records `seq, timestamp_ns, descriptor`, contiguous storage),
//!   with [`Map::detect_loop`] implementing the loop-closure rule shared with `dejavu eval`. Its
//!   queries screen an 8-bit copy of the map with a proven bound and re-score exactly only what
//!   the bound cannot rule out: exact answers for a quarter of the bytes read.
//!   [`Map::distance_rows`] gives a sequence matcher its input: the exact distances from stored
//!   frames to every older place, batched (`rows.rs`); [`distance_matrix`] every distance between
//!   two matrices, as an [`ndarray::Array2`].
//! - [`MapFile`] / [`DurableMap`]: the append-only, checksummed map file with configurable
//!   [`FlushPolicy`], values stored at a [`Precision`] (f32 or f16) and the projection id in its
//!   versioned header ([`MapFormat`]), its places grouped in [`Session`]s and joined by the
//!   sequence matcher's [`Link`]s; format and guarantees in `docs/MAPFILE.md`.
//! - [`IndexKind`] / [`IndexOptions`]: exact search, or an approximate index (HNSW, the `usearch`
//!   crate) whose candidates are re-ranked exactly, saved beside the map file and checked
//!   against it on reload ([`IndexReport`]); [`Map::candidate_rows`] gives a sequence matcher
//!   each frame's candidate places with exact distances. `docs/algorithms/search.md`.
//! - [`Map::frames_elapsed`] / [`Map::stamp_gaps`]: the frames a stored frame's stamp says were
//!   never stored before it (capture stamps: a bag's, a video's), and their sum per session.
#![warn(missing_docs)]

mod ann;
mod approx;
mod distances;
mod file;
mod format;
mod indexfile;
mod link;
mod map;
mod rows;
mod screen;
mod search;
mod session;
mod stamps;

pub use ann::{
    ANN_BATCH, AUTO_MAX_DIM, AUTO_MIN_PLACES, AnnError, AnnParams, GraphPrecision,
    GraphPrecisionParseError, IndexKind, IndexKindParseError, IndexOptions, RESCALE_MAX_ROWS,
};
pub use distances::distance_matrix;
pub use file::{
    DurableMap, FORMAT_VERSION, FORMAT_VERSION_1, FORMAT_VERSION_2, FORMAT_VERSION_3, FlushPolicy,
    FlushPolicyParseError, INDEX_SAVE_EVERY, InsertError, LoadReport, MAGIC, MapFile, MapFileError,
    Merged, TornTail, record_len, record_len_as,
};
pub use format::{F16_MAX, MapFormat, Precision, PrecisionParseError};
pub use indexfile::{IndexFileInfo, IndexFileState, IndexReport, index_file_state, index_path};
pub use link::Link;
pub use map::{Map, MapError, MapSpec, Match, RecordRef};
pub use search::{MatRef, Neighbour, knn, knn_single_run};
pub use session::{
    MAX_SESSION_NAME, Session, SessionNameError, UNNAMED_SESSION, validate_session_name,
};
pub use stamps::{MAX_GAP, MIN_STAMP_PERIODS, STAMP_PERIODS, StampGaps, stamp_gaps};

/// Errors of the search functions: malformed matrices.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum IndexError {
    /// A matrix was declared with 0 values per row.
    #[error("matrix dim is 0")]
    ZeroDim,
    /// The data length is not rows × dim.
    #[error("matrix data holds {len} values, not rows {rows} × dim {dim}")]
    Shape {
        /// Values given.
        len: usize,
        /// Rows declared.
        rows: usize,
        /// Values per row declared.
        dim: usize,
    },
    /// A value is NaN or infinite.
    #[error(
        "matrix value at row {row}, column {col} is {value} (NaN and infinities are not allowed)"
    )]
    NonFinite {
        /// Row of the value.
        row: usize,
        /// Column of the value.
        col: usize,
        /// The value.
        value: f32,
    },
    /// An `ndarray` view is not in standard (row-major, contiguous) layout.
    #[error("matrix view of {rows} × {dim} is not row-major and contiguous")]
    NotRowMajor {
        /// Rows of the view.
        rows: usize,
        /// Columns of the view.
        dim: usize,
    },
    /// Queries and references have different dims.
    #[error("queries are {queries}-d but references are {refs}-d")]
    DimMismatch {
        /// Values per query row.
        queries: usize,
        /// Values per reference row.
        refs: usize,
    },
}
