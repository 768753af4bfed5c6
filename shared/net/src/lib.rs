//! # dejavu-net
//!
//! Network definitions for the dejavu CNN engine: the Caffe `deploy.prototxt` parser, the
//! layer graph and shape inference, weight files (safetensors and binary `.caffemodel`), and the
//! model registry with its search path. Nothing here runs a network; `dejavu-engine` does.

#![warn(missing_docs)]

pub mod caffemodel;
pub mod error;
pub mod graph;
pub mod limits;
pub mod model;
pub mod prototxt;
pub mod registry;
pub mod shapes;
pub mod weights;

pub use error::NetError;
pub use graph::{
    ConvParams, InnerProductParams, Layer, LayerKind, LrnParams, NetDef, PoolMethod, PoolParams,
    RoundMode, Shape,
};
pub use model::{Model, Preprocess, ResizeMode, WeightsOrigin};
pub use prototxt::{load_prototxt, parse_prototxt};
pub use registry::{
    ModelEntry, SearchDir, SearchPath, WeightsStatus, list_models, load_model, load_model_dir,
};
pub use shapes::{BlobShapes, Tap};
pub use weights::{BlobSpec, ParamSpec, param_specs};
pub use weights::{Tensor, Weights};
