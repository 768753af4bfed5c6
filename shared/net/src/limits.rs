//! Explicit limits on every size read from a network definition or a weight file, so that a
//! hostile or corrupt file is refused with an error naming it instead of exhausting memory or
//! the stack. The table with the reasons for each value is `docs/LIMITS.md`.

use std::io::Read;
use std::path::Path;

use crate::error::NetError;

/// Largest prototxt accepted, in bytes (the bundled definitions are under 40 KB).
pub const MAX_PROTOTXT_BYTES: usize = 16 << 20;
/// Deepest nesting of `{ }` / `< >` blocks in a prototxt (real definitions nest 3 deep).
pub const MAX_PROTOTXT_DEPTH: usize = 64;
/// Largest integer a prototxt may give any size parameter (input dims, `num_output`, kernel,
/// stride, pad, group, `local_size`).
pub const MAX_PARAM_VALUE: usize = 1 << 24;
/// Most values one blob may hold per image (2^28 f32 = 1 GiB).
pub const MAX_BLOB_VALUES: usize = 1 << 28;
/// Most values one learned tensor (a layer's weight) may hold (2^28 f32 = 1 GiB).
pub const MAX_TENSOR_VALUES: usize = 1 << 28;
/// Most learned values a whole network may hold (2^30 f32 = 4 GiB).
pub const MAX_NET_PARAMS: usize = 1 << 30;
/// Largest weight file (`.caffemodel`, `.safetensors`) accepted, in bytes.
pub const MAX_WEIGHTS_BYTES: u64 = 4 << 30;
/// Largest safetensors JSON header accepted, in bytes (the format's own cap is 100 MB).
pub const MAX_SAFETENSORS_HEADER: u64 = 16 << 20;
/// Largest mean image (`*.binaryproto`) accepted, in bytes.
pub const MAX_MEAN_BYTES: u64 = 64 << 20;

/// Reads a whole file of at most `limit` bytes; a longer file is an error naming it, and no
/// buffer larger than the limit is ever allocated (the read stops one byte past it).
pub fn read_capped(path: &Path, limit: u64, what: &str) -> Result<Vec<u8>, NetError> {
    let io = |source| NetError::Io { file: path.to_owned(), source };
    let file = std::fs::File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    let too_big = |len: u64| NetError::TooLarge {
        file: path.to_owned(),
        what: what.to_owned(),
        size: len,
        limit,
    };
    if len > limit {
        return Err(too_big(len));
    }
    let mut bytes = Vec::with_capacity(usize::try_from(len).unwrap_or(0));
    file.take(limit.saturating_add(1)).read_to_end(&mut bytes).map_err(io)?;
    if bytes.len() as u64 > limit {
        return Err(too_big(bytes.len() as u64));
    }
    Ok(bytes)
}

/// The product of `dims`, or `None` when it overflows or exceeds `limit`.
pub fn product_within(dims: &[usize], limit: usize) -> Option<usize> {
    dims.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d)).filter(|&n| n <= limit)
}
