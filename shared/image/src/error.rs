//! Errors of image input; each names the file (or frame) and the problem.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("{file}: cannot read: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{file}: unsupported or unrecognised image format (supported: JPEG, PNG, PPM/PGM/PBM/PAM)"
    )]
    Unsupported { file: PathBuf },
    #[error("{file}: corrupt or truncated {format} image: {message}")]
    Corrupt { file: PathBuf, format: String, message: String },
    #[error("{file}: image is empty ({width}x{height})")]
    Empty { file: PathBuf, width: u32, height: u32 },
    #[error(
        "{name}: {got} bytes of RGB data do not make a {width}x{height} image ({expected} bytes)"
    )]
    RawSize { name: String, got: usize, expected: usize, width: usize, height: usize },
    #[error(
        "output buffer holds {got} values, expected {expected} ({batch} image(s) of 3x{h}x{w})"
    )]
    OutputSize { got: usize, expected: usize, batch: usize, h: usize, w: usize },
    #[error("invalid preprocessing: {0}")]
    Preprocess(String),
}
