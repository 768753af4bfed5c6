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

/// Frame `t`'s distance row on a route of `route` positions driven again and again, against
/// the first `places` frames: frame `j` is at route position `j % route`, and frames at `t`'s
/// position (±1, the route a loop) are true matches.
pub fn lap_row(rng: &mut ChaCha8Rng, route: usize, t: usize, places: usize) -> Vec<f32> {
    (0..places)
        .map(|j| {
            let noise: f32 = rng.random_range(0.0..0.3);
            if on_route(route, j, t, 1) { 0.75 + noise } else { 0.9 + noise }
        })
        .collect()
}

/// Frames `a` and `b` are within `tolerance` positions of each other on the looping route.
pub fn on_route(route: usize, a: usize, b: usize, tolerance: usize) -> bool {
    let off = (a % route).abs_diff(b % route);
    off.min(route - off) <= tolerance
}

/// A traversal at the reference's speed with about a fifth of its frames dropped in runs of
/// one to three, from reference place `from`: the frame after `e − 1` dropped ones is `e`
/// places on. Returns each frame's frames elapsed and its place.
pub fn dropped(rng: &mut ChaCha8Rng, from: usize, frames: usize) -> (Vec<u32>, Vec<usize>) {
    let elapsed: Vec<u32> = (0..frames)
        .map(|t| if t > 0 && rng.random_range(0..5) == 0 { rng.random_range(2..=4) } else { 1 })
        .collect();
    let place = elapsed
        .iter()
        .scan(from, |p, &e| {
            *p += e as usize;
            Some(*p - 1)
        })
        .collect();
    (elapsed, place)
}
