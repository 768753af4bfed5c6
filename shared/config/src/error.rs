//! The error of reading, parsing or validating a config file.

use std::path::PathBuf;

/// Why a config file was refused: every variant names the file, and a bad value its key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file cannot be read.
    #[error("config {path}: cannot read: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// What reading it said.
        source: std::io::Error,
    },
    /// The file is not valid TOML, has an unknown key or a value of the wrong type (the
    /// message names the key), or the config cannot be serialised.
    #[error("config {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message (it quotes the offending line).
        message: String,
    },
    /// A value is out of range or contradicts another (`key` names it).
    #[error("config {path}: key `{key}`: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The key, as written in the file (`mapper.threshold`).
        key: &'static str,
        /// What is wrong with its value.
        message: String,
    },
}
