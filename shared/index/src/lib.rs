//! # dejavu-index
//!
//! The map: descriptor records, the durable append-only map file, exact nearest-neighbour search as a matrix product.
