//! A stage's latency summary (plain old data, sent over shared memory) and the markdown table
//! of summaries.

use std::fmt::Write as _;

use crate::Stage;

/// Latency summary of one stage, in nanoseconds. `#[repr(C)]`, 64 bytes, no padding, plain
/// old data: safe to place in a shared-memory message as is.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    bytemuck::Pod,
    bytemuck::Zeroable,
)]
#[repr(C)]
pub struct StageSummary {
    /// The stage's `repr(u32)` value ([`Stage::from_u32`]).
    pub stage: u32,
    /// Reserved, 0.
    pub reserved: u32,
    /// Samples recorded.
    pub count: u64,
    /// Smallest sample.
    pub min_ns: u64,
    /// Median.
    pub p50_ns: u64,
    /// 90th percentile.
    pub p90_ns: u64,
    /// 99th percentile.
    pub p99_ns: u64,
    /// Largest sample.
    pub max_ns: u64,
    /// Mean.
    pub mean_ns: f64,
}

impl StageSummary {
    /// The stage, if the `stage` field holds a known value.
    pub fn stage(&self) -> Option<Stage> {
        Stage::from_u32(self.stage)
    }
}

/// A duration in nanoseconds as a short human string: `850 ns`, `12.3 µs`, `1.52 ms`, `2.41 s`.
pub fn format_ns(ns: u64) -> String {
    let v = ns as f64;
    match ns {
        0..1_000 => format!("{ns} ns"),
        1_000..1_000_000 => format!("{} µs", three(v / 1e3)),
        1_000_000..1_000_000_000 => format!("{} ms", three(v / 1e6)),
        _ => format!("{} s", three(v / 1e9)),
    }
}

/// Three significant digits.
fn three(x: f64) -> String {
    if x >= 100.0 {
        format!("{x:.0}")
    } else if x >= 10.0 {
        format!("{x:.1}")
    } else {
        format!("{x:.2}")
    }
}

/// The markdown latency table: `| stage | count | p50 | p90 | p99 | max | mean |`, one row per
/// summary in the order given, durations with their unit (ns, µs, ms, s).
pub fn render_table(summaries: &[StageSummary]) -> String {
    let mut out = String::from(
        "| stage | count | p50 | p90 | p99 | max | mean |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for s in summaries {
        let name = s
            .stage()
            .map_or_else(|| format!("stage #{}", s.stage), |st| st.display_name().to_owned());
        let mean =
            if s.mean_ns.is_finite() && s.mean_ns >= 0.0 { s.mean_ns.round() as u64 } else { 0 };
        let _ = writeln!(
            out,
            "| {name} | {} | {} | {} | {} | {} | {} |",
            s.count,
            format_ns(s.p50_ns),
            format_ns(s.p90_ns),
            format_ns(s.p99_ns),
            format_ns(s.max_ns),
            format_ns(mean)
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::StageHistograms;

    #[test]
    fn summary_layout_is_fixed_and_round_trips() {
        assert_eq!(std::mem::size_of::<StageSummary>(), 64);
        let mut h = StageHistograms::new();
        h.record_ns(Stage::Decode, 1234);
        let s = h.summary(Stage::Decode);
        let back: StageSummary = bytemuck::pod_read_unaligned(bytemuck::bytes_of(&s));
        assert_eq!(back, s);
        let json = serde_json::to_string(&s).expect("a summary serialises");
        let again: StageSummary = serde_json::from_str(&json).expect("and reads back");
        assert_eq!(again, s);
    }

    #[test]
    fn table_has_one_row_per_summary_with_units() {
        let mut h = StageHistograms::new();
        h.record_ns(Stage::Transport, 11_500);
        h.record_ns(Stage::Forward, 155_000_000);
        let t = render_table(&h.summaries());
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 4, "{t}");
        assert!(lines[0].starts_with("| stage | count | p50 | p90 | p99 | max |"));
        assert!(lines[2].starts_with("| transport | 1 | 11.5 µs |"), "{t}");
        assert!(lines[3].starts_with("| CNN forward | 1 | 155 ms |"), "{t}");
        assert_eq!(format_ns(999), "999 ns");
        assert_eq!(format_ns(2_410_000_000), "2.41 s");
    }
}
