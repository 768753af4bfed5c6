//! # dejavu-index
//!
//! The map: descriptor records, the durable append-only map file, exact nearest-neighbour search
//! as a matrix product.
//!
//! - [`knn`] / [`knn_single_run`]: exact k-NN by Euclidean distance over row-major f32 matrices
//!   ([`MatRef`]), batched as GEMM blocks (`gemm` crate) and spread over threads (rayon), with
//!   bounded memory; algorithm in `docs/algorithms/search.md`.
//! - [`Map`]: the in-memory map (records `seq, timestamp_ns, descriptor`, contiguous storage),
//!   with [`Map::detect_loop`] implementing the loop-closure rule shared with `dejavu eval`. Its
//!   queries screen an 8-bit copy of the map with a proven bound and re-score exactly only what
//!   the bound cannot rule out: exact answers for a quarter of the bytes read.
//!   [`Map::distance_rows`] gives a sequence matcher its input: the exact distances from stored
//!   frames to every older place, batched (`rows.rs`).
//! - [`MapFile`] / [`DurableMap`]: the append-only, checksummed map file with configurable
//!   [`FlushPolicy`]; format and guarantees in `docs/MAPFILE.md`.

mod distances;
mod file;
mod map;
mod rows;
mod screen;
mod search;

pub use distances::distance_matrix;
pub use file::{
    DurableMap, FORMAT_VERSION, FlushPolicy, FlushPolicyParseError, InsertError, LoadReport, MAGIC,
    MapFile, MapFileError, TornTail, record_len,
};
pub use map::{Map, MapError, MapSpec, Match, RecordRef};
pub use search::{MatRef, Neighbour, knn, knn_single_run};

/// Errors of the search functions: malformed matrices.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum IndexError {
    /// A matrix was declared with 0 values per row.
    #[error("matrix dim is 0")]
    ZeroDim,
    /// The data length is not rows × dim.
    #[error("matrix data holds {len} values, not rows {rows} × dim {dim}")]
    Shape { len: usize, rows: usize, dim: usize },
    /// A value is NaN or infinite.
    #[error(
        "matrix value at row {row}, column {col} is {value} (NaN and infinities are not allowed)"
    )]
    NonFinite { row: usize, col: usize, value: f32 },
    /// Queries and references have different dims.
    #[error("queries are {queries}-d but references are {refs}-d")]
    DimMismatch { queries: usize, refs: usize },
}
