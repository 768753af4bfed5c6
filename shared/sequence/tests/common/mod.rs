//! What the sequence crate's test files share.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Distance rows of a query traversal against `places` references where query frame `t` is at
/// reference position `truth(t)` (None: a place the reference never saw).
pub fn traversal(
    rng: &mut ChaCha8Rng,
    places: usize,
    frames: usize,
    truth: impl Fn(usize) -> Option<usize>,
) -> Vec<Vec<f32>> {
    (0..frames)
        .map(|t| {
            (0..places)
                .map(|j| {
                    let noise: f32 = rng.random_range(0.0..0.3);
                    match truth(t) {
                        // A true match is only somewhat closer than chance: single frames are
                        // often wrong, sequences are not.
                        Some(r) if r.abs_diff(j) <= 1 => 0.75 + noise,
                        _ => 0.9 + noise,
                    }
                })
                .collect()
        })
        .collect()
}
