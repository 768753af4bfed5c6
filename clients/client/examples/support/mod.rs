//! What the round-trip examples share: percentiles and a Corridor run's stage histograms.

use dejavu_telemetry::{Stage, StageHistograms};

/// p50 / p90 / p99 / max of `ns`, in microseconds (sorts `ns`; it must not be empty).
pub fn percentiles(ns: &mut [u64]) -> String {
    ns.sort_unstable();
    let n = ns.len();
    let p = |q: f64| ns[((q * (n - 1) as f64).round() as usize).min(n - 1)] as f64 / 1e3;
    format!(
        "p50 {:.0} us, p90 {:.0} us, p99 {:.0} us, max {:.0} us",
        p(0.5),
        p(0.9),
        p(0.99),
        ns[n - 1] as f64 / 1e3
    )
}

/// Histograms holding a Corridor run's stages (222 frames, each stage spread over half to twice
/// its magnitude in a release run on a 2-core VM) and `queries` query searches: what a mapper
/// that served that run summarises for each reply. What a summary costs depends on where the
/// values lie (its quantiles walk the buckets from the lowest), not on how many there are.
pub fn corridor_histograms(queries: usize) -> StageHistograms {
    let mut h = StageHistograms::new();
    let stages: [(Stage, u64); 10] = [
        (Stage::Decode, 2_500_000),
        (Stage::FramePublish, 15_000),
        (Stage::QueueWait, 40_000_000),
        (Stage::Transport, 60_000),
        (Stage::Preprocess, 1_500_000),
        (Stage::Forward, 45_000_000),
        (Stage::DescriptorPublish, 20_000),
        (Stage::IndexInsert, 150_000),
        (Stage::Search, 900_000),
        (Stage::EndToEnd, 120_000_000),
    ];
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut jitter = |v: u64| {
        // xorshift
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        v / 2 + (x % (v + v / 2 + 1))
    };
    for f in 0..222u64 {
        for &(s, v) in &stages {
            h.record_ns(s, jitter(v));
        }
        h.record_frame(f * 33_000_000);
    }
    for _ in 0..queries {
        h.record_ns(Stage::Search, jitter(200_000));
    }
    h
}
