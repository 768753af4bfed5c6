//! The one error type of the evaluation crate. Every variant names the file (and where it
//! applies the line or key) and what is wrong with it.

use std::path::PathBuf;

use dejavu_dataset::DatasetError;

/// Why an evaluation could not be run or written.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A file could not be read or created.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What the OS reported.
        source: std::io::Error,
    },
    /// A manifest, an image folder or a ground-truth file is unusable.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// An image could not be decoded.
    #[error("images {}: {message}", path.display())]
    Images {
        /// The image file.
        path: PathBuf,
        /// The decoder's complaint.
        message: String,
    },
    /// The descriptor cache holds an unreadable or mismatched entry.
    #[error("descriptor cache {}: {message}", path.display())]
    Cache {
        /// The cache file.
        path: PathBuf,
        /// The problem.
        message: String,
    },
    /// Descriptors could not be computed, or do not fit together.
    #[error("{what}: {message}")]
    Descriptors {
        /// What was being described or matched (model, layer, image set).
        what: String,
        /// The problem.
        message: String,
    },
    /// A report, a curve file or a plot could not be written.
    #[error("writing {}: {message}", path.display())]
    Output {
        /// The output file.
        path: PathBuf,
        /// The problem.
        message: String,
    },
}

impl EvalError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        EvalError::Io { path: path.into(), source }
    }
}

/// `Result` with [`EvalError`].
pub type Result<T, E = EvalError> = std::result::Result<T, E>;
