//! Errors of image input; each names the file (or frame) and the problem.

use std::path::PathBuf;

/// Why an image could not be read or turned into a network input.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// The file cannot be read.
    #[error("{file}: cannot read: {source}")]
    Io {
        /// The file.
        file: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not in a supported format.
    #[error(
        "{file}: unsupported or unrecognised image format (supported: JPEG, PNG, PPM/PGM/PBM/PAM)"
    )]
    Unsupported {
        /// The file.
        file: PathBuf,
    },
    /// The file does not decode.
    #[error("{file}: corrupt or truncated {format} image: {message}")]
    Corrupt {
        /// The file.
        file: PathBuf,
        /// The format it claims.
        format: String,
        /// The decoder's message.
        message: String,
    },
    /// The image has no pixels.
    #[error("{file}: image is empty ({width}x{height})")]
    Empty {
        /// The file.
        file: PathBuf,
        /// Its width.
        width: u32,
        /// Its height.
        height: u32,
    },
    /// Raw RGB data whose length does not match its stated size.
    #[error(
        "{name}: {got} bytes of RGB data do not make a {width}x{height} image ({expected} bytes)"
    )]
    RawSize {
        /// The frame's name.
        name: String,
        /// Bytes given.
        got: usize,
        /// Bytes `width x height x 3`.
        expected: usize,
        /// Stated width.
        width: usize,
        /// Stated height.
        height: usize,
    },
    /// The output buffer does not hold the batch's network inputs.
    #[error(
        "output buffer holds {got} values, expected {expected} ({batch} image(s) of 3x{h}x{w})"
    )]
    OutputSize {
        /// Values the buffer holds.
        got: usize,
        /// Values expected.
        expected: usize,
        /// Images in the batch.
        batch: usize,
        /// Network input height.
        h: usize,
        /// Network input width.
        w: usize,
    },
    /// The preprocessing settings cannot be applied.
    #[error("invalid preprocessing: {0}")]
    Preprocess(String),
}
