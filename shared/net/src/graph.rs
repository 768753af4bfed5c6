//! The layer graph of a network: what each layer computes, which blobs it reads and writes,
//! and the shape of every blob (per image; the batch dimension is separate).

/// Shape of one blob for a single image, in Caffe's C, H, W order.
/// Fully connected outputs are `C x 1 x 1`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Shape {
    /// Channels.
    pub c: usize,
    /// Height.
    pub h: usize,
    /// Width.
    pub w: usize,
}

impl Shape {
    /// `c x h x w`.
    pub const fn new(c: usize, h: usize, w: usize) -> Self {
        Self { c, h, w }
    }
    /// Number of values per image (the descriptor dimension of this blob). Saturates instead of
    /// wrapping; shape inference refuses any blob over [`crate::limits::MAX_BLOB_VALUES`].
    pub const fn len(&self) -> usize {
        self.c.saturating_mul(self.h).saturating_mul(self.w)
    }
    /// Number of values per image, `None` when it overflows `usize`.
    pub const fn checked_len(&self) -> Option<usize> {
        match self.c.checked_mul(self.h) {
            Some(ch) => ch.checked_mul(self.w),
            None => None,
        }
    }
    /// Whether the blob holds no value.
    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl std::fmt::Display for Shape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}x{}", self.c, self.h, self.w)
    }
}

/// A convolution's parameters (Caffe's `convolution_param`).
#[derive(Clone, Debug, PartialEq)]
pub struct ConvParams {
    /// Output channels.
    pub num_output: usize,
    /// Kernel height.
    pub kernel_h: usize,
    /// Kernel width.
    pub kernel_w: usize,
    /// Vertical stride.
    pub stride_h: usize,
    /// Horizontal stride.
    pub stride_w: usize,
    /// Zero rows added above and below.
    pub pad_h: usize,
    /// Zero columns added left and right.
    pub pad_w: usize,
    /// Channel groups (input and output channels split into this many independent parts).
    pub group: usize,
    /// Whether a bias blob follows the weights.
    pub bias_term: bool,
}

/// What a pooling window computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoolMethod {
    /// The window's largest value.
    Max,
    /// The window's mean (Caffe's `AVE`).
    Ave,
}

/// Output-size rounding of a pooling layer. Caffe always rounds up (`Ceil`) and clips the last
/// window to the padded input; `Floor` exists for networks converted from other frameworks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RoundMode {
    /// Round the output size up (Caffe).
    Ceil,
    /// Round the output size down.
    Floor,
}

/// A pooling layer's parameters (Caffe's `pooling_param`).
#[derive(Clone, Debug, PartialEq)]
pub struct PoolParams {
    /// Max or average.
    pub method: PoolMethod,
    /// Window height.
    pub kernel_h: usize,
    /// Window width.
    pub kernel_w: usize,
    /// Vertical stride.
    pub stride_h: usize,
    /// Horizontal stride.
    pub stride_w: usize,
    /// Padding above and below.
    pub pad_h: usize,
    /// Padding left and right.
    pub pad_w: usize,
    /// Pool over the whole input (kernel = input size, stride 1, pad 0).
    pub global: bool,
    /// How the output size is rounded.
    pub round: RoundMode,
}

/// Local response normalisation across channels, Caffe semantics:
/// `y = x / (k + alpha / local_size * sum_{window} x^2) ^ beta`.
#[derive(Clone, Debug, PartialEq)]
pub struct LrnParams {
    /// Channels in the window.
    pub local_size: usize,
    /// Scale of the window's sum of squares.
    pub alpha: f32,
    /// Exponent.
    pub beta: f32,
    /// Additive constant.
    pub k: f32,
}

/// A fully connected layer's parameters (Caffe's `inner_product_param`).
#[derive(Clone, Debug, PartialEq)]
pub struct InnerProductParams {
    /// Output values.
    pub num_output: usize,
    /// Whether a bias blob follows the weights.
    pub bias_term: bool,
}

/// What a layer computes. Parameters follow Caffe's `LayerParameter` fields.
#[derive(Clone, Debug, PartialEq)]
pub enum LayerKind {
    /// Declares a network input blob of the given per-image shape.
    Input(Shape),
    /// Weights: `[num_output, c_in / group, kernel_h, kernel_w]`, then bias `[num_output]`.
    Convolution(ConvParams),
    /// `y = max(x, 0) + negative_slope * min(x, 0)`.
    ReLU {
        /// The slope below 0 (0 for a plain ReLU).
        negative_slope: f32,
    },
    /// Local response normalisation across channels.
    Lrn(LrnParams),
    /// Max or average pooling.
    Pooling(PoolParams),
    /// Weights: `[num_output, c_in * h_in * w_in]` (input flattened in C,H,W order), then bias.
    InnerProduct(InnerProductParams),
    /// Concatenation along the channel axis (Caffe axis 1).
    Concat,
    /// Identity at inference.
    Dropout,
    /// Softmax across channels.
    Softmax,
    /// Caffe BatchNorm with global statistics. Blobs: mean `[c]`, variance `[c]`,
    /// scale factor `[1]` (mean and variance are divided by it); `y = (x - mean) / sqrt(var + eps)`.
    BatchNorm {
        /// Added to the variance.
        eps: f32,
    },
    /// Per-channel `y = gamma * x (+ beta)`. Blobs: gamma `[c]`, then beta `[c]` if `bias_term`.
    Scale {
        /// Whether a beta blob follows gamma.
        bias_term: bool,
    },
}

impl LayerKind {
    /// Caffe's type string for this layer ("Convolution", "ReLU", ...).
    pub fn type_name(&self) -> &'static str {
        match self {
            LayerKind::Input(_) => "Input",
            LayerKind::Convolution(_) => "Convolution",
            LayerKind::ReLU { .. } => "ReLU",
            LayerKind::Lrn(_) => "LRN",
            LayerKind::Pooling(_) => "Pooling",
            LayerKind::InnerProduct(_) => "InnerProduct",
            LayerKind::Concat => "Concat",
            LayerKind::Dropout => "Dropout",
            LayerKind::Softmax => "Softmax",
            LayerKind::BatchNorm { .. } => "BatchNorm",
            LayerKind::Scale { .. } => "Scale",
        }
    }
}

/// One layer: a name, what it computes, and the blobs it reads (`bottoms`) and writes (`tops`).
/// A layer whose top equals its bottom works in place (ReLU, Dropout, BatchNorm, Scale).
#[derive(Clone, Debug, PartialEq)]
pub struct Layer {
    /// The layer's name (unique in the network).
    pub name: String,
    /// What it computes.
    pub kind: LayerKind,
    /// The blobs it reads.
    pub bottoms: Vec<String>,
    /// The blobs it writes.
    pub tops: Vec<String>,
}

/// A whole network definition, layers in execution (file) order.
#[derive(Clone, Debug, PartialEq)]
pub struct NetDef {
    /// The network's name (the prototxt's `name`).
    pub name: String,
    /// Its layers.
    pub layers: Vec<Layer>,
}
