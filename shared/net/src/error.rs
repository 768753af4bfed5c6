//! Errors of network definitions, weight files and the model registry. Each variant names the
//! file (or network) and the object that failed, so a message alone tells the user what to fix.

use std::path::PathBuf;

/// Why a network definition, a weight file or a model cannot be loaded.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// A file cannot be read.
    #[error("{file}: cannot read: {source}")]
    Io {
        /// The file.
        file: PathBuf,
        /// What reading it said.
        #[source]
        source: std::io::Error,
    },

    /// A file larger than the limit for its kind (see `docs/LIMITS.md`).
    #[error(
        "{file}: {what} is {size} bytes, larger than the limit of {limit} bytes (docs/LIMITS.md)"
    )]
    TooLarge {
        /// The file.
        file: PathBuf,
        /// What is too large (the file, one of its records).
        what: String,
        /// Its size in bytes.
        size: u64,
        /// The limit in bytes.
        limit: u64,
    },

    /// A prototxt that is not valid protobuf text format.
    #[error("{file}:{line}:{col}: syntax error: {message}")]
    Syntax {
        /// The file.
        file: PathBuf,
        /// The line (from 1).
        line: usize,
        /// The column (from 1).
        col: usize,
        /// What was expected or found.
        message: String,
    },

    /// A prototxt that parses but describes something we cannot build (unknown layer type,
    /// unsupported parameter, missing field).
    #[error("{file}: layer '{layer}': {problem}")]
    Definition {
        /// The file.
        file: PathBuf,
        /// The layer.
        layer: String,
        /// What cannot be built.
        problem: String,
    },

    /// A graph that does not fit together (unknown bottom blob, impossible shape, bad in-place use).
    #[error("network '{net}': layer '{layer}': {problem}")]
    Graph {
        /// The network's name.
        net: String,
        /// The layer.
        layer: String,
        /// What does not fit.
        problem: String,
    },

    /// A graph error found while loading the definition in `file`.
    #[error("{file}: {source}")]
    InFile {
        /// The file.
        file: PathBuf,
        /// The graph error.
        #[source]
        source: Box<NetError>,
    },

    /// A weight file that cannot be decoded at all.
    #[error("{file}: not a valid {format} file: {problem}")]
    WeightsFormat {
        /// The file.
        file: PathBuf,
        /// The format it was read as (`safetensors`, `caffemodel`).
        format: &'static str,
        /// What is wrong.
        problem: String,
    },

    /// A weight file lacking a tensor a layer needs.
    #[error(
        "{file}: tensor '{tensor}' for layer '{layer}' is missing (expected shape {expected:?})"
    )]
    MissingTensor {
        /// The file.
        file: PathBuf,
        /// The layer.
        layer: String,
        /// The tensor's name.
        tensor: String,
        /// The shape the layer needs.
        expected: Vec<usize>,
    },

    /// A tensor whose shape is not the one its layer needs.
    #[error("{file}: tensor '{tensor}' has shape {found:?}, expected {expected:?}")]
    TensorShape {
        /// The file.
        file: PathBuf,
        /// The tensor's name.
        tensor: String,
        /// The shape the layer needs.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },

    /// A tensor that cannot be used (its data type, its length, its values).
    #[error("{file}: tensor '{tensor}': {problem}")]
    Tensor {
        /// The file.
        file: PathBuf,
        /// The tensor's name.
        tensor: String,
        /// What is wrong with it.
        problem: String,
    },

    /// A `.caffemodel` lacking a layer the prototxt has learned parameters for.
    #[error("{file}: no weights for layer '{layer}' ({kind}) of the network definition")]
    MissingLayer {
        /// The file.
        file: PathBuf,
        /// The layer.
        layer: String,
        /// Its type.
        kind: &'static str,
    },

    /// A `.caffemodel` layer with another number of weight blobs than its type has.
    #[error("{file}: layer '{layer}' has {found} weight blobs, expected {expected}")]
    BlobCount {
        /// The file.
        file: PathBuf,
        /// The layer.
        layer: String,
        /// The blobs its type has.
        expected: usize,
        /// The blobs in the file.
        found: usize,
    },

    /// A model metadata file (`model.json`) that does not parse or makes no sense.
    #[error("{file}: bad model metadata: {problem}")]
    Metadata {
        /// The file.
        file: PathBuf,
        /// What is wrong.
        problem: String,
    },

    /// A model name that is neither bundled, nor in the search path, nor a model folder.
    #[error(
        "unknown model '{name}': not a bundled model, not found in the search path ({searched}), and not a folder holding a deploy.prototxt"
    )]
    UnknownModel {
        /// The name asked for.
        name: String,
        /// The folders searched.
        searched: String,
    },

    /// A model folder that cannot be used (no network definition in it, or several).
    #[error("{dir}: {problem}")]
    ModelDir {
        /// The folder.
        dir: PathBuf,
        /// What is wrong with it.
        problem: String,
    },

    /// A tap (a layer or blob to read descriptors from) the network does not have.
    #[error("network '{net}': unknown layer or blob '{name}'; valid taps: {valid}")]
    UnknownTap {
        /// The network's name.
        net: String,
        /// The tap asked for.
        name: String,
        /// The taps the network has.
        valid: String,
    },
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
