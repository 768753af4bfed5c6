//! The one error type of the dataset crate. Every variant names the file (and where it applies
//! the line or key) and what is wrong with it.

use std::path::PathBuf;

/// Why a manifest, a traversal's image folder or a ground-truth file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS reported.
        source: std::io::Error,
    },
    /// The manifest is not valid TOML, lacks a key, has an unknown or misplaced one, or
    /// disagrees with what it describes.
    #[error("manifest {}: {message}", path.display())]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// The key and the problem.
        message: String,
    },
    /// A ground-truth file is malformed or does not fit the image counts.
    #[error("ground truth {}{}: {message}", path.display(), line.map(|l| format!(" line {l}")).unwrap_or_default())]
    GroundTruth {
        /// The ground-truth file.
        path: PathBuf,
        /// The 1-based line, for text formats.
        line: Option<usize>,
        /// The problem.
        message: String,
    },
    /// An image folder is missing, empty or has a gap in its frame numbering.
    #[error("images {}: {message}", path.display())]
    Images {
        /// The folder.
        path: PathBuf,
        /// The problem.
        message: String,
    },
}

impl DatasetError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DatasetError::Io { path: path.into(), source }
    }
}

/// `Result` with [`DatasetError`].
pub type Result<T, E = DatasetError> = std::result::Result<T, E>;
