//! The layer graph of a network: what each layer computes, which blobs it reads and writes,
//! and the shape of every blob (per image; the batch dimension is separate).

/// Shape of one blob for a single image, in Caffe's C, H, W order.
/// Fully connected outputs are `C x 1 x 1`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Shape {
    pub c: usize,
    pub h: usize,
    pub w: usize,
}

impl Shape {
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
    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl std::fmt::Display for Shape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}x{}", self.c, self.h, self.w)
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct ConvParams {
    pub num_output: usize,
    pub kernel_h: usize,
    pub kernel_w: usize,
    pub stride_h: usize,
    pub stride_w: usize,
    pub pad_h: usize,
    pub pad_w: usize,
    pub group: usize,
    pub bias_term: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoolMethod {
    Max,
    Ave,
}

/// Output-size rounding of a pooling layer. Caffe always rounds up (`Ceil`) and clips the last
/// window to the padded input; `Floor` exists for networks converted from other frameworks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RoundMode {
    Ceil,
    Floor,
}

#[derive(Clone, Debug, PartialEq)]
pub struct PoolParams {
    pub method: PoolMethod,
    pub kernel_h: usize,
    pub kernel_w: usize,
    pub stride_h: usize,
    pub stride_w: usize,
    pub pad_h: usize,
    pub pad_w: usize,
    /// Pool over the whole input (kernel = input size, stride 1, pad 0).
    pub global: bool,
    pub round: RoundMode,
}

/// Local response normalisation across channels, Caffe semantics:
/// `y = x / (k + alpha / local_size * sum_{window} x^2) ^ beta`.
#[derive(Clone, Debug, PartialEq)]
pub struct LrnParams {
    pub local_size: usize,
    pub alpha: f32,
    pub beta: f32,
    pub k: f32,
}

#[derive(Clone, Debug, PartialEq)]
pub struct InnerProductParams {
    pub num_output: usize,
    pub bias_term: bool,
}

/// What a layer computes. Parameters follow Caffe's `LayerParameter` fields.
#[derive(Clone, Debug, PartialEq)]
pub enum LayerKind {
    /// Declares a network input blob of the given per-image shape.
    Input(Shape),
    /// Weights: `[num_output, c_in / group, kernel_h, kernel_w]`, then bias `[num_output]`.
    Convolution(ConvParams),
    ReLU {
        negative_slope: f32,
    },
    Lrn(LrnParams),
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
        eps: f32,
    },
    /// Per-channel `y = gamma * x (+ beta)`. Blobs: gamma `[c]`, then beta `[c]` if `bias_term`.
    Scale {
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
    pub name: String,
    pub kind: LayerKind,
    pub bottoms: Vec<String>,
    pub tops: Vec<String>,
}

/// A whole network definition, layers in execution (file) order.
#[derive(Clone, Debug, PartialEq)]
pub struct NetDef {
    pub name: String,
    pub layers: Vec<Layer>,
}
