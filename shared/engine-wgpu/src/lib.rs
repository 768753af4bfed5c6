//! # dejavu-engine-wgpu
//!
//! The wgpu backend of the engine: WGSL compute kernels for every layer type, weights uploaded once, only tap blobs read back.
