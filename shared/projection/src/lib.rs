//! # dejavu-projection
//!
//! Compact descriptors: a linear projection of a layer's L2-normalised descriptor to D values.
//! Two kinds: PCA with regularised whitening, trained on descriptors of images that are never
//! evaluated ([`train_pca`], through the N x N Gram matrix), and a data-independent orthogonal
//! random projection ([`random_orthogonal`]). Optional signed square roots before and after;
//! the output is always L2-normalised. A [`Projection`] is stored as safetensors with its model,
//! layer, shape, kind, training data and a content id ([`Projection::id`]); [`Projection::load`]
//! refuses a truncated or edited file, a wrong shape and non-finite values, and
//! [`Projection::check`] one made for another model or layer. [`Projection::apply`] (one
//! descriptor, calling thread) and [`Projection::apply_batch`] (rows, rayon) use GEMM.
//! The method and its defaults: docs/algorithms/projection.md.
#![warn(missing_docs)]

pub mod error;
pub mod file;
mod linalg;
pub mod projection;
pub mod train;

pub use error::{ProjectionError, Result};
pub use projection::{Kind, Meta, Projection};
pub use train::{PcaParams, Purpose, random_orthogonal, train_pca};
