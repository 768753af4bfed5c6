//! Errors of network definitions, weight files and the model registry. Each variant names the
//! file (or network) and the object that failed, so a message alone tells the user what to fix.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("{file}: cannot read: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// A file larger than the limit for its kind (see `docs/LIMITS.md`).
    #[error(
        "{file}: {what} is {size} bytes, larger than the limit of {limit} bytes (docs/LIMITS.md)"
    )]
    TooLarge { file: PathBuf, what: String, size: u64, limit: u64 },

    /// A prototxt that is not valid protobuf text format.
    #[error("{file}:{line}:{col}: syntax error: {message}")]
    Syntax { file: PathBuf, line: usize, col: usize, message: String },

    /// A prototxt that parses but describes something we cannot build (unknown layer type,
    /// unsupported parameter, missing field).
    #[error("{file}: layer '{layer}': {problem}")]
    Definition { file: PathBuf, layer: String, problem: String },

    /// A graph that does not fit together (unknown bottom blob, impossible shape, bad in-place use).
    #[error("network '{net}': layer '{layer}': {problem}")]
    Graph { net: String, layer: String, problem: String },

    /// A graph error found while loading the definition in `file`.
    #[error("{file}: {source}")]
    InFile {
        file: PathBuf,
        #[source]
        source: Box<NetError>,
    },

    /// A weight file that cannot be decoded at all.
    #[error("{file}: not a valid {format} file: {problem}")]
    WeightsFormat { file: PathBuf, format: &'static str, problem: String },

    #[error(
        "{file}: tensor '{tensor}' for layer '{layer}' is missing (expected shape {expected:?})"
    )]
    MissingTensor { file: PathBuf, layer: String, tensor: String, expected: Vec<usize> },

    #[error("{file}: tensor '{tensor}' has shape {found:?}, expected {expected:?}")]
    TensorShape { file: PathBuf, tensor: String, expected: Vec<usize>, found: Vec<usize> },

    #[error("{file}: tensor '{tensor}': {problem}")]
    Tensor { file: PathBuf, tensor: String, problem: String },

    /// A `.caffemodel` lacking a layer the prototxt has learned parameters for.
    #[error("{file}: no weights for layer '{layer}' ({kind}) of the network definition")]
    MissingLayer { file: PathBuf, layer: String, kind: &'static str },

    #[error("{file}: layer '{layer}' has {found} weight blobs, expected {expected}")]
    BlobCount { file: PathBuf, layer: String, expected: usize, found: usize },

    /// A model metadata file (`model.json`) that does not parse or makes no sense.
    #[error("{file}: bad model metadata: {problem}")]
    Metadata { file: PathBuf, problem: String },

    #[error(
        "unknown model '{name}': not a bundled model, not found in the search path ({searched}), and not a folder holding a deploy.prototxt"
    )]
    UnknownModel { name: String, searched: String },

    #[error("{dir}: {problem}")]
    ModelDir { dir: PathBuf, problem: String },

    #[error("network '{net}': unknown layer or blob '{name}'; valid taps: {valid}")]
    UnknownTap { net: String, name: String, valid: String },
}

impl NetError {
    /// Attach the file a graph error came from (other errors already name theirs).
    pub fn in_file(self, file: impl Into<PathBuf>) -> Self {
        match self {
            e @ NetError::Graph { .. } | e @ NetError::UnknownTap { .. } => {
                NetError::InFile { file: file.into(), source: Box::new(e) }
            }
            e => e,
        }
    }
}
