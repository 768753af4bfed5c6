//! Per-stage latency histograms and the frame counter.

use std::time::Duration;

use hdrhistogram::Histogram;

use crate::{Stage, StageSummary, elapsed_ns, now_ns};

/// `(frames − 1) / span` between the stamps of the first and last counted frame; `None` with
/// fewer than two frames or a zero span.
fn frames_per_second(frames: u64, first: u64, last: u64) -> Option<f64> {
    let span = last.checked_sub(first)?;
    (frames >= 2 && span > 0).then(|| (frames - 1) as f64 / (span as f64 * 1e-9))
}

/// Highest value a histogram tracks: 10 minutes; longer samples are counted as 10 minutes.
const MAX_TRACKED_NS: u64 = 600_000_000_000;
/// Significant decimal digits kept (0.1% relative precision).
const SIGFIG: u8 = 3;

/// Per-stage latency histograms with nanosecond resolution (3 significant digits, 1 ns to
/// 10 min), and a frame counter for frames/s over the wall-clock window from the first to the
/// last counted frame.
#[derive(Debug, Clone)]
pub struct StageHistograms {
    hists: Vec<Histogram<u64>>,
    frames: u64,
    first_frame_ns: u64,
    last_frame_ns: u64,
}

impl Default for StageHistograms {
    fn default() -> Self {
        Self::new()
    }
}

impl StageHistograms {
    /// Empty histograms.
    pub fn new() -> Self {
        let hists = Stage::ALL
            .iter()
            .map(|_| {
                Histogram::new_with_bounds(1, MAX_TRACKED_NS, SIGFIG)
                    .expect("constant histogram bounds are valid")
            })
            .collect();
        Self { hists, frames: 0, first_frame_ns: 0, last_frame_ns: 0 }
    }

    /// Records one sample of `stage`.
    pub fn record(&mut self, stage: Stage, d: Duration) {
        self.record_ns(stage, u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
    }

    /// Records one sample of `stage`, in nanoseconds (0 is counted as 1 ns; beyond 10 min as 10 min).
    pub fn record_ns(&mut self, stage: Stage, ns: u64) {
        if let Some(h) = self.hists.get_mut(stage.index()) {
            h.saturating_record(ns.clamp(1, MAX_TRACKED_NS));
        }
    }

    /// Runs `f` inside a `tracing` debug span named `stage` (field `stage = name`) and records
    /// its duration (measured with [`now_ns`]) as one sample of `stage`.
    pub fn time<T>(&mut self, stage: Stage, f: impl FnOnce() -> T) -> T {
        let span = tracing::debug_span!("stage", stage = stage.name());
        let _entered = span.enter();
        let t0 = now_ns();
        let out = f();
        self.record_ns(stage, elapsed_ns(t0, now_ns()));
        out
    }

    /// Counts one frame through the pipeline at stamp `at_ns` ([`now_ns`]).
    pub fn record_frame(&mut self, at_ns: u64) {
        if self.frames == 0 || at_ns < self.first_frame_ns {
            self.first_frame_ns = at_ns;
        }
        self.last_frame_ns = self.last_frame_ns.max(at_ns);
        self.frames += 1;
    }

    /// Adds every sample and frame of `other`.
    pub fn merge(&mut self, other: &StageHistograms) {
        for (a, b) in self.hists.iter_mut().zip(&other.hists) {
            // Same bounds on both sides, so addition cannot fail; values beyond are saturated anyway.
            let _ = a.add(b);
        }
        if other.frames > 0 {
            if self.frames == 0 {
                self.first_frame_ns = other.first_frame_ns;
            } else {
                self.first_frame_ns = self.first_frame_ns.min(other.first_frame_ns);
            }
            self.last_frame_ns = self.last_frame_ns.max(other.last_frame_ns);
            self.frames += other.frames;
        }
    }

    /// Forgets every sample and frame.
    pub fn reset(&mut self) {
        self.hists.iter_mut().for_each(Histogram::reset);
        self.frames = 0;
        self.first_frame_ns = 0;
        self.last_frame_ns = 0;
    }

    /// Samples recorded for `stage`.
    pub fn count(&self, stage: Stage) -> u64 {
        self.hists.get(stage.index()).map_or(0, Histogram::len)
    }

    /// Summary of one stage (all zero when it has no sample).
    pub fn summary(&self, stage: Stage) -> StageSummary {
        let mut s = StageSummary { stage: stage as u32, ..StageSummary::default() };
        if let Some(h) = self.hists.get(stage.index())
            && !h.is_empty()
        {
            s.count = h.len();
            s.min_ns = h.min();
            s.p50_ns = h.value_at_quantile(0.50);
            s.p90_ns = h.value_at_quantile(0.90);
            s.p99_ns = h.value_at_quantile(0.99);
            s.max_ns = h.max();
            s.mean_ns = h.mean();
        }
        s
    }

    /// Summaries of the stages with at least one sample, in pipeline order.
    pub fn summaries(&self) -> Vec<StageSummary> {
        Stage::ALL.iter().map(|&st| self.summary(st)).filter(|s| s.count > 0).collect()
    }

    /// Frames per second between the first and last counted frame.
    pub fn frames_per_second(&self) -> Option<f64> {
        frames_per_second(self.frames, self.first_frame_ns, self.last_frame_ns)
    }

    /// Frames counted.
    pub fn frames(&self) -> u64 {
        self.frames
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_known_distribution() {
        let mut h = StageHistograms::new();
        for us in 1..=1000u64 {
            h.record(Stage::Forward, Duration::from_micros(us));
        }
        let s = h.summary(Stage::Forward);
        assert_eq!(s.count, 1000);
        let close =
            |got: u64, want: u64| (got as f64 - want as f64).abs() <= want as f64 * 0.001 + 1.0;
        assert!(close(s.p50_ns, 500_000), "{s:?}");
        assert!(close(s.p90_ns, 900_000), "{s:?}");
        assert!(close(s.p99_ns, 990_000), "{s:?}");
        assert!(close(s.max_ns, 1_000_000), "{s:?}");
        assert!(close(s.min_ns, 1_000), "{s:?}");
        assert!((s.mean_ns - 500_500.0).abs() < 500.0, "{s:?}");
        assert_eq!(h.count(Stage::Decode), 0);
        assert_eq!(h.summaries().len(), 1);
    }

    #[test]
    fn merge_adds_samples_and_frames() {
        let mut a = StageHistograms::new();
        let mut b = StageHistograms::new();
        a.record_ns(Stage::Transport, 10_000);
        b.record_ns(Stage::Transport, 30_000);
        b.record_ns(Stage::Search, 5_000);
        a.record_frame(2_000_000_000);
        b.record_frame(1_000_000_000);
        b.record_frame(3_000_000_000);
        a.merge(&b);
        assert_eq!(a.count(Stage::Transport), 2);
        assert_eq!(a.count(Stage::Search), 1);
        assert!(a.summary(Stage::Transport).max_ns.abs_diff(30_000) <= 30);
        assert_eq!(a.frames(), 3);
        // 3 frames over 2 s: 2 intervals / 2 s = 1 frame/s.
        assert!((a.frames_per_second().unwrap_or(0.0) - 1.0).abs() < 1e-9);
        assert_eq!(a.summaries().len(), 2);
        assert_eq!(a.summary(Stage::Search).stage(), Some(Stage::Search));
        a.reset();
        assert_eq!(a.count(Stage::Transport), 0);
        assert_eq!(a.frames_per_second(), None);
    }

    #[test]
    fn time_records_the_closure() {
        let mut h = StageHistograms::new();
        let v = h.time(Stage::Search, || {
            std::thread::sleep(Duration::from_millis(3));
            7
        });
        assert_eq!(v, 7);
        let s = h.summary(Stage::Search);
        assert_eq!(s.count, 1);
        assert!(s.max_ns >= 3_000_000, "{s:?}");
    }
}
