//! # dejavu-mapper
//!
//! Map/index process: stores descriptors, detects loop closures, publishes them and answers queries.

fn main() {}
