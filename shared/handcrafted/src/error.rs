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
    MissingVocabulary { method: Method },
    /// A vocabulary trained for another method was handed to an extractor.
    #[error("vocabulary was trained for {found}, but the extractor is {expected}")]
    VocabularyMismatch { expected: Method, found: Method },
    /// GIST takes no vocabulary.
    #[error("gist takes no vocabulary (it has no learned part)")]
    UnexpectedVocabulary,
    /// The image cannot be described (too small, empty).
    #[error("image of {width}x{height} pixels cannot be described: {reason}")]
    BadImage { width: u32, height: u32, reason: String },
    /// Training could not proceed (too few images or descriptors, degenerate data).
    #[error("vocabulary training for {method} failed: {reason}")]
    Training { method: Method, reason: String },
    /// Fitting a model (k-means, PCA, GMM) failed on the data given.
    #[error("fitting {model} failed: {reason}")]
    Fit { model: &'static str, reason: String },
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    /// A training image could not be decoded.
    #[error("{}: cannot decode image: {source}", path.display())]
    Decode { path: PathBuf, source: image::ImageError },
    /// A vocabulary file is not in the documented format (wrong magic, truncated, bad checksum, NaN).
    #[error("{}: not a valid dejavu vocabulary file: {reason}", path.display())]
    Format { path: PathBuf, reason: String },
}
