//! A loadable model: its network definition, its weights (or a clearly labelled seeded random
//! stand-in for architecture-only definitions), its input preprocessing and class labels.

use crate::graph::NetDef;
use crate::weights::Weights;

/// How an image becomes the network input.
#[derive(Clone, Debug, PartialEq)]
pub struct Preprocess {
    /// The network's input width in pixels.
    pub input_w: usize,
    /// The network's input height in pixels.
    pub input_h: usize,
    /// Subtracted from each channel, in B, G, R order, on the 0..255 scale.
    pub mean_bgr: [f32; 3],
    /// Multiplied in after mean subtraction (1.0 for Caffe nets, 1/255 for the Places SqueezeNet).
    pub scale: f32,
    /// How the image is brought to the input size.
    pub resize: ResizeMode,
}

/// Whole-image resize (the paper's choice and the default) or resize-shorter-side + centre crop.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ResizeMode {
    /// The whole image resized to the input size (aspect ratio not kept).
    #[default]
    Whole,
    /// The shorter side resized to the input size, then the centre cropped.
    CenterCrop,
}

/// Where a model's weights came from.
#[derive(Clone, Debug, PartialEq)]
pub enum WeightsOrigin {
    /// Real pretrained weights read from this file.
    Pretrained(std::path::PathBuf),
    /// Architecture-only definition filled with seeded random weights: valid for `inspect` and
    /// `bench` only, never for descriptors anyone should trust.
    SeededRandom(u64),
}

/// A network ready to run: its definition, weights, preprocessing and labels.
#[derive(Clone, Debug)]
pub struct Model {
    /// Registry name (`squeezenet`, `alexnet`, ...) or the folder it was loaded from.
    pub name: String,
    /// The network definition.
    pub net: NetDef,
    /// Its learned parameters.
    pub weights: Weights,
    /// Where the weights came from (a file, or seeded random ones).
    pub weights_origin: WeightsOrigin,
    /// How an image becomes its input.
    pub preprocess: Preprocess,
    /// Class labels of its output, when it is a classifier with a labels file.
    pub labels: Option<Vec<String>>,
    /// Where the definition was found (bundled, a search-path folder, a user folder).
    pub source: String,
}

impl Model {
    /// True for real pretrained weights, false for seeded random stand-ins.
    pub fn is_pretrained(&self) -> bool {
        matches!(self.weights_origin, WeightsOrigin::Pretrained(_))
    }

    /// A one-line label for output: "pretrained (path)" or "SEEDED RANDOM WEIGHTS (...)".
    pub fn weights_label(&self) -> String {
        match &self.weights_origin {
            WeightsOrigin::Pretrained(p) => format!("pretrained ({})", p.display()),
            WeightsOrigin::SeededRandom(seed) => format!(
                "SEEDED RANDOM WEIGHTS (seed {seed}; architecture only: valid for inspect and bench, not for descriptors)"
            ),
        }
    }
}
