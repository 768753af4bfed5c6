//! Helpers shared by the image crate's test binaries.

pub use dejavu_dataset::test_support::missing;
