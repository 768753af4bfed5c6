//! The end-of-run report of `dejavu up` (and of each `dejavu profile` run).

use std::fmt::Write as _;
use std::time::Duration;

use dejavu_client::{LoopClosure, Reply};

/// Closures listed in the report.
const SHOWN: usize = 8;

/// The end-of-run report.
pub struct Summary {
    /// Closures received this run.
    pub closures: u64,
    /// The most recent of them (at most [`super::watcher::RECENT_CLOSURES`]), oldest first.
    pub recent_closures: Vec<LoopClosure>,
    /// The mapper's statistics before it stopped (None: it did not answer).
    pub stats: Option<Reply>,
    pub restarts: Vec<(String, u32)>,
    pub interrupted: bool,
    pub wall: Duration,
    pub backend: String,
}

impl Summary {
    pub fn render(&self) -> String {
        let mut o = String::new();
        let _ = writeln!(o, "\n== dejavu run summary ({} backend) ==", self.backend);
        if let Some(r) = &self.stats {
            let st = &r.stats;
            let _ = writeln!(
                o,
                "frames in map: {} (received this run: {}, rejected: {}), closures: {}, model {} layer {} dim {}",
                st.frames, st.received, st.rejected, self.closures, st.model, st.layer, st.dim
            );
            let _ = writeln!(
                o,
                "not stored: {} (loop-tested, too close to the last stored place: not keyframes)",
                st.not_stored
            );
            let _ = writeln!(
                o,
                "duplicates: {} (frames sent again, already stored), gap refusals: {} (sent again), skipped by the source: {} (never stored)",
                st.duplicates, st.gaps, st.skipped
            );
            let _ = writeln!(
                o,
                "throughput: {:.2} frames/s (mapper, first to last frame); wall time {:.1} s",
                st.frames_per_s,
                self.wall.as_secs_f64()
            );
            let _ = writeln!(o, "\n{}", dejavu_telemetry::render_table(&r.stages));
        } else {
            let _ = writeln!(
                o,
                "closures: {} (no statistics: the mapper did not answer)",
                self.closures
            );
        }
        if !self.recent_closures.is_empty() {
            let last: Vec<String> = self
                .recent_closures
                .iter()
                .rev()
                .take(SHOWN)
                .map(|c| format!("{}->{}", c.query_seq, c.match_seq))
                .collect();
            let _ = writeln!(o, "latest closures (newest first): {}", last.join(", "));
        }
        for (name, n) in &self.restarts {
            if *n > 0 {
                let _ = writeln!(o, "{name}: restarted {n} time(s)");
            }
        }
        o
    }
}
