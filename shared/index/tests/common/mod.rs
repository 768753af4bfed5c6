//! Helpers shared by the map-file test binaries.

use dejavu_index::MapSpec;

pub fn spec(dim: usize) -> MapSpec {
    MapSpec { model: "squeezenet1_1".into(), layer: "pool5".into(), dim }
}

/// A deterministic descriptor for `seq`.
pub fn desc(seq: u64, dim: usize) -> Vec<f32> {
    (0..dim).map(|i| ((seq as f32 + 1.0) * (i as f32 + 0.5)).sin()).collect()
}
