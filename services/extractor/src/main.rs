//! # dejavu-extractor
//!
//! Feature-extractor process: subscribes to frames, runs the CNN engine, publishes descriptors per configured layer.

fn main() {}
