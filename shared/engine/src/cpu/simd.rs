//! Runtime CPU-feature dispatch for our own loops (pooling, LRN, im2col, bias + activation):
//! [`simd`] runs a closure compiled for AVX-512 (or AVX2 + FMA) where the CPU has it (see
//! dejavu-simd).

pub use dejavu_simd::simd;
