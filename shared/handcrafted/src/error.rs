//! The crate's one error type.

use std::path::PathBuf;

use crate::Method;

/// Everything that can go wrong while training, loading or applying a hand-crafted descriptor.
#[derive(Debug, thiserror::Error)]
pub enum HandcraftedError {
    /// A descriptor name that is not one of `gist`, `bovw`, `vlad`, `fv`.
    #[error("unknown hand-crafted descriptor {0:?}: expected one of gist, bovw, vlad, fv")]
    UnknownMethod(String),
    /// BoVW, VLAD and FV need a trained vocabulary.
    #[error(
        "{method} needs a vocabulary: train one (Vocabulary::train) or load one (Vocabulary::load)"
    )]
    MissingVocabulary {
        /// The method.
        method: Method,
    },
    /// A vocabulary trained for another method was handed to an extractor.
    #[error("vocabulary was trained for {found}, but the extractor is {expected}")]
    VocabularyMismatch {
        /// The extractor's method.
        expected: Method,
        /// The vocabulary's.
        found: Method,
    },
    /// GIST takes no vocabulary.
    #[error("gist takes no vocabulary (it has no learned part)")]
    UnexpectedVocabulary,
    /// The image cannot be described (too small, empty).
    #[error("image of {width}x{height} pixels cannot be described: {reason}")]
    BadImage {
        /// Its width.
        width: u32,
        /// Its height.
        height: u32,
        /// Why it cannot be described.
        reason: String,
    },
    /// Training could not proceed (too few images or descriptors, degenerate data).
    #[error("vocabulary training for {method} failed: {reason}")]
    Training {
        /// The method trained for.
        method: Method,
        /// What went wrong.
        reason: String,
    },
    /// Fitting a model (k-means, PCA, GMM) failed on the data given.
    #[error("fitting {model} failed: {reason}")]
    Fit {
        /// The model fitted.
        model: &'static str,
        /// What went wrong.
        reason: String,
    },
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A training image could not be decoded.
    #[error("{}: cannot decode image: {source}", path.display())]
    Decode {
        /// The file.
        path: PathBuf,
        /// The decoder's error.
        source: image::ImageError,
    },
    /// A vocabulary file is not in the documented format (wrong magic, truncated, bad checksum, NaN).
    #[error("{}: not a valid dejavu vocabulary file: {reason}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
}
