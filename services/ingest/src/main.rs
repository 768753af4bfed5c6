//! # dejavu-ingest
//!
//! Camera-ingest process: reads an image folder or dataset traversal and publishes frames into loaned iceoryx2 shared memory.

fn main() {}
