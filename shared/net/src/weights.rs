//! Learned parameters of a network, keyed by layer name, each layer's blobs in Caffe order
//! (see [`crate::graph::LayerKind`] for the order of each layer type).

use std::collections::BTreeMap;

/// A dense f32 tensor in row-major order (Caffe / PyTorch layout, e.g. OIHW for kernels).
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Tensor {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// All learned blobs of a network: `layer name -> blobs in Caffe order`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Weights {
    pub layers: BTreeMap<String, Vec<Tensor>>,
}

impl Weights {
    pub fn layer(&self, name: &str) -> Option<&[Tensor]> {
        self.layers.get(name).map(Vec::as_slice)
    }
}
