//! # dejavu-handcrafted
//!
//! The paper's hand-crafted baselines, so that CNN descriptors can be compared against them on the
//! same data with the same matcher:
//!
//! * [`Method::Gist`] — GIST (Oliva & Torralba 2001, the reference `LMgist` code): 512 dims, no
//!   learned part. See `docs/algorithms/gist.md`.
//! * dense SIFT ([`sift`]) on a grid at four scales (Chatfield et al. 2011, VLFeat `phow` style),
//!   the local descriptor the three encodings below aggregate. See `docs/algorithms/sift.md`.
//! * [`Method::Bovw`] — bag of visual words, 1024 k-means words, hard assignment, L2 (1024 dims).
//! * [`Method::Vlad`] — VLAD on PCA-80 SIFT, 256 k-means centres, intra + power + L2 (20480 dims).
//! * [`Method::Fv`] — improved Fisher vector on PCA-80 SIFT, 256-component diagonal GMM, power + L2
//!   (40960 dims).
//!
//! The learned parts (k-means words, PCA, GMM) live in a [`Vocabulary`], trained from a seed on
//! images that must never be among the evaluated queries, saved to and loaded from a documented
//! binary file. A [`HandcraftedExtractor`] turns one `image::RgbImage` into the final normalised
//! vector.
//!
//! ```no_run
//! use dejavu_handcrafted::{HandcraftedExtractor, Method, Vocabulary};
//! # fn main() -> Result<(), dejavu_handcrafted::HandcraftedError> {
//! let training: Vec<image::RgbImage> = vec![]; // images that are never queries
//! let vocab = Vocabulary::train(Method::Vlad, &training, 42, &indicatif::ProgressBar::hidden())?;
//! vocab.save("vlad.vocab")?;
//! let ex = HandcraftedExtractor::new(Method::Vlad, Some(Vocabulary::load("vlad.vocab")?))?;
//! let v = ex.describe(&image::RgbImage::new(640, 480))?;
//! assert_eq!(v.len(), ex.dim());
//! # Ok(()) }
//! ```

#![warn(missing_docs)]

mod encode;
mod error;
pub mod gist;
mod gmm;
mod grey;
mod kmeans;
mod linalg;
mod pca;
pub mod sift;
mod vocab;

use std::fmt;
use std::str::FromStr;

pub use encode::{bovw_encode, fisher_encode, vlad_encode};
pub use error::HandcraftedError;
pub use gist::{Gist, GistParams};
pub use gmm::Gmm;
pub use grey::GreyImage;
pub use kmeans::{KMeans, KMeansParams};
pub use pca::Pca;
pub use sift::{DenseSift, SiftParams};
pub use vocab::{TrainingParams, Vocabulary};

/// Number of k-means words of the BoVW vocabulary.
pub const BOVW_WORDS: usize = 1024;
/// Number of k-means centres of the VLAD vocabulary.
pub const VLAD_CENTRES: usize = 256;
/// Number of diagonal Gaussians of the Fisher-vector GMM.
pub const FV_COMPONENTS: usize = 256;
/// Dimension SIFT is reduced to by PCA before VLAD and FV.
pub const PCA_DIM: usize = 80;

/// One of the paper's hand-crafted whole-image descriptors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Method {
    /// GIST, 4 scales x 8 orientations x 4x4 grid = 512 dims.
    Gist,
    /// Bag of visual words over dense SIFT, 1024 words.
    Bovw,
    /// VLAD over PCA-80 dense SIFT, 256 centres x 80 = 20480 dims.
    Vlad,
    /// Improved Fisher vector over PCA-80 dense SIFT, 2 x 256 x 80 = 40960 dims.
    Fv,
}

impl Method {
    /// All methods, in the paper's table order.
    pub const ALL: [Method; 4] = [Method::Gist, Method::Bovw, Method::Vlad, Method::Fv];

    /// The short lower-case name used on the command line and in `results.csv`.
    pub fn name(self) -> &'static str {
        match self {
            Method::Gist => "gist",
            Method::Bovw => "bovw",
            Method::Vlad => "vlad",
            Method::Fv => "fv",
        }
    }

    /// Length of the final descriptor.
    pub fn dim(self) -> usize {
        match self {
            Method::Gist => 512,
            Method::Bovw => BOVW_WORDS,
            Method::Vlad => VLAD_CENTRES * PCA_DIM,
            Method::Fv => 2 * FV_COMPONENTS * PCA_DIM,
        }
    }

    /// Whether the method needs a trained [`Vocabulary`] (everything but GIST).
    pub fn needs_vocabulary(self) -> bool {
        self != Method::Gist
    }

    pub(crate) fn code(self) -> u32 {
        match self {
            Method::Gist => 0,
            Method::Bovw => 1,
            Method::Vlad => 2,
            Method::Fv => 3,
        }
    }

    pub(crate) fn from_code(code: u32) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.code() == code)
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = HandcraftedError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let lower = s.trim().to_ascii_lowercase();
        match lower.as_str() {
            "gist" => Ok(Method::Gist),
            "bovw" | "bow" => Ok(Method::Bovw),
            "vlad" => Ok(Method::Vlad),
            "fv" | "fisher" => Ok(Method::Fv),
            _ => Err(HandcraftedError::UnknownMethod(s.to_string())),
        }
    }
}

enum Inner {
    Gist(Gist),
    Encoded { sift: DenseSift, vocab: Vocabulary },
}

/// Turns one image into one final, L2-normalised hand-crafted descriptor.
///
/// Cheap to share between threads (`&self` methods, `Sync`); building it plans the FFTs (GIST) or
/// checks the vocabulary (the others).
pub struct HandcraftedExtractor {
    method: Method,
    inner: Inner,
}

impl HandcraftedExtractor {
    /// An extractor for `method`. GIST takes `None`; BoVW, VLAD and FV need the vocabulary trained
    /// for that same method.
    pub fn new(method: Method, vocabulary: Option<Vocabulary>) -> Result<Self, HandcraftedError> {
        let inner = match (method, vocabulary) {
            (Method::Gist, None) => Inner::Gist(Gist::new(GistParams::default())),
            (Method::Gist, Some(_)) => return Err(HandcraftedError::UnexpectedVocabulary),
            (m, None) => return Err(HandcraftedError::MissingVocabulary { method: m }),
            (m, Some(v)) => {
                if v.method() != m {
                    return Err(HandcraftedError::VocabularyMismatch {
                        expected: m,
                        found: v.method(),
                    });
                }
                Inner::Encoded { sift: DenseSift::new(v.sift_params().clone()), vocab: v }
            }
        };
        Ok(HandcraftedExtractor { method, inner })
    }

    /// The method this extractor computes.
    pub fn method(&self) -> Method {
        self.method
    }

    /// Length of the vectors [`describe`](Self::describe) returns.
    pub fn dim(&self) -> usize {
        self.method.dim()
    }

    /// The final normalised descriptor of `img` (length [`dim`](Self::dim)).
    pub fn describe(&self, img: &image::RgbImage) -> Result<Vec<f32>, HandcraftedError> {
        match &self.inner {
            Inner::Gist(g) => g.describe(img),
            Inner::Encoded { sift, vocab } => {
                let descs = sift.describe_rgb(img)?;
                vocab.encode(&descs)
            }
        }
    }
}
