//! The one error type of the evaluation crate. Every variant names the file (and where it
//! applies the line or key) and what is wrong with it.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("manifest {}: {message}", path.display())]
    Manifest { path: PathBuf, message: String },
    #[error("ground truth {}{}: {message}", path.display(), line.map(|l| format!(" line {l}")).unwrap_or_default())]
    GroundTruth { path: PathBuf, line: Option<usize>, message: String },
    #[error("images {}: {message}", path.display())]
    Images { path: PathBuf, message: String },
    #[error("descriptor cache {}: {message}", path.display())]
    Cache { path: PathBuf, message: String },
    #[error("{what}: {message}")]
    Descriptors { what: String, message: String },
    #[error("writing {}: {message}", path.display())]
    Output { path: PathBuf, message: String },
}

impl EvalError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        EvalError::Io { path: path.into(), source }
    }
}

pub type Result<T, E = EvalError> = std::result::Result<T, E>;
