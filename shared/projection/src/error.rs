//! The errors of training, loading and applying a projection.

use std::path::PathBuf;

/// What went wrong; every error about a file names the file.
#[derive(Debug, thiserror::Error)]
pub enum ProjectionError {
    /// The file could not be read or written.
    #[error("projection file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// Not a safetensors file, or a truncated one.
    #[error(
        "projection file {path}: not a readable safetensors file ({message}); truncated or not a projection?"
    )]
    Format {
        /// The file.
        path: PathBuf,
        /// What the safetensors reader said.
        message: String,
    },
    /// A metadata key is missing or holds an impossible value.
    #[error("projection file {path}: metadata '{key}': {message}")]
    Metadata {
        /// The file.
        path: PathBuf,
        /// The metadata key.
        key: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// A tensor is missing or has the wrong shape or type.
    #[error("projection file {path}: tensor '{tensor}': {message}")]
    Tensor {
        /// The file.
        path: PathBuf,
        /// The tensor name.
        tensor: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// A tensor holds NaN or an infinity.
    #[error(
        "projection file {path}: tensor '{tensor}' holds a non-finite value ({value}) at index {index}"
    )]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// The tensor name.
        tensor: &'static str,
        /// The first bad position (flat index).
        index: usize,
        /// The bad value.
        value: f32,
    },
    /// The stored content id does not match the content: the file was edited or damaged.
    #[error(
        "projection file {path}: content id {stored} does not match its content ({computed}): the file was modified or is damaged"
    )]
    IdMismatch {
        /// The file.
        path: PathBuf,
        /// The id in its metadata.
        stored: String,
        /// The id of what it holds.
        computed: String,
    },
    /// The projection was trained for another model, layer or input size than it is used with.
    #[error(
        "projection {source_name}: trained for {what} '{trained}', but {used_with} is '{actual}'"
    )]
    Mismatch {
        /// The file (or id) of the projection.
        source_name: String,
        /// `model`, `layer` or `input dim`.
        what: &'static str,
        /// What it was trained for.
        trained: String,
        /// What it is used with.
        actual: String,
        /// Where the other value comes from (a config key, a command-line option).
        used_with: String,
    },
    /// A vector of the wrong length was given to `apply`.
    #[error("projection {id}: input of {found} values, expected a multiple of {expected}")]
    InputDim {
        /// The projection id.
        id: String,
        /// Its input dimension.
        expected: usize,
        /// The length given.
        found: usize,
    },
    /// Training cannot produce the asked-for projection.
    #[error("training a projection: {0}")]
    Training(String),
}

/// Shorthand.
pub type Result<T> = std::result::Result<T, ProjectionError>;
