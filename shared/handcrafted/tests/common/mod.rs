//! Helpers shared by the hand-crafted descriptors' test binaries.

pub use dejavu_dataset::test_support::missing;
