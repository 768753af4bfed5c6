//! # dejavu-telemetry
//!
//! Telemetry: tracing set-up, per-stage latency histograms (hdrhistogram) and their report.
//!
//! - [`init_tracing`]: one `tracing-subscriber` set-up for every dejavu process, filtered by
//!   `DEJAVU_LOG` (else `RUST_LOG`, else `info`).
//! - [`Stage`]: the pipeline stages that are timed, from decode to end-to-end.
//! - [`StageHistograms`]: one nanosecond-resolution histogram per stage, plus a frame counter
//!   for frames/s; [`StageHistograms::snapshot`] gives a fixed-size `#[repr(C)]`
//!   [`StatsSnapshot`] a service can send over shared memory to `dejavu stats`.
//! - [`render_table`]: the markdown latency table (stage | count | p50 | p90 | p99 | max | mean);
//!   [`render_summary`]: that table plus frames/s, from a snapshot.
//! - [`now_ns`]: `CLOCK_MONOTONIC` in nanoseconds, comparable across processes on one machine
//!   (unlike `std::time::Instant`), for stamps carried in messages.

use std::fmt::{self, Write as _};
use std::str::FromStr;
use std::time::Duration;

use hdrhistogram::Histogram;

/// Errors of the telemetry set-up.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    /// The log filter in `DEJAVU_LOG` / `RUST_LOG` does not parse.
    #[error("log filter {var}={value:?} is invalid: {reason}")]
    BadFilter { var: &'static str, value: String, reason: String },
    /// A global tracing subscriber was already installed by someone else.
    #[error("a global tracing subscriber is already installed: {0}")]
    AlreadyInstalled(String),
}

/// Installs the process-wide tracing subscriber: human-readable lines on stderr, each tagged
/// with `service_name`, filtered by `DEJAVU_LOG`, else `RUST_LOG`, else `info`.
/// Calling it twice in one process is an error ([`TelemetryError::AlreadyInstalled`]).
pub fn init_tracing(service_name: &str) -> Result<(), TelemetryError> {
    let filter = log_filter(
        std::env::var("DEJAVU_LOG").ok().as_deref(),
        std::env::var("RUST_LOG").ok().as_deref(),
    )?;
    let service = service_name.to_owned();
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .fmt_fields(tracing_subscriber::fmt::format::DefaultFields::new())
        .event_format(ServiceFormat {
            service,
            inner: tracing_subscriber::fmt::format().with_target(false),
        })
        .try_init()
        .map_err(|e| TelemetryError::AlreadyInstalled(e.to_string()))
}

/// The log filter from the values of `DEJAVU_LOG` and `RUST_LOG` (first non-empty wins, else
/// `info`); an invalid filter is an error naming the variable and its value.
pub fn log_filter(
    dejavu_log: Option<&str>,
    rust_log: Option<&str>,
) -> Result<tracing_subscriber::EnvFilter, TelemetryError> {
    let (var, value) = [("DEJAVU_LOG", dejavu_log), ("RUST_LOG", rust_log)]
        .into_iter()
        .find_map(|(v, s)| s.filter(|s| !s.trim().is_empty()).map(|s| (v, s)))
        .unwrap_or(("default", "info"));
    tracing_subscriber::EnvFilter::builder().parse(value).map_err(|e| TelemetryError::BadFilter {
        var,
        value: value.to_owned(),
        reason: e.to_string(),
    })
}

/// Event format that prefixes each line with the service name.
struct ServiceFormat<F> {
    service: String,
    inner: F,
}

impl<S, N, F> tracing_subscriber::fmt::FormatEvent<S, N> for ServiceFormat<F>
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
    N: for<'a> tracing_subscriber::fmt::FormatFields<'a> + 'static,
    F: tracing_subscriber::fmt::FormatEvent<S, N>,
{
    fn format_event(
        &self,
        ctx: &tracing_subscriber::fmt::FmtContext<'_, S, N>,
        mut writer: tracing_subscriber::fmt::format::Writer<'_>,
        event: &tracing::Event<'_>,
    ) -> fmt::Result {
        write!(writer, "[{}] ", self.service)?;
        self.inner.format_event(ctx, writer, event)
    }
}

/// Nanoseconds of `CLOCK_MONOTONIC`: one clock for every process on the machine (stamps taken
/// in the ingest process and read in the mapper compare directly). Not related to wall time.
pub fn now_ns() -> u64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    let secs = u64::try_from(t.tv_sec).unwrap_or(0);
    let nanos = u64::try_from(t.tv_nsec).unwrap_or(0);
    secs.saturating_mul(1_000_000_000).saturating_add(nanos)
}

/// Nanoseconds from stamp `from` to stamp `to` (both from [`now_ns`]), 0 if `to` is earlier.
pub fn elapsed_ns(from: u64, to: u64) -> u64 {
    to.saturating_sub(from)
}

/// Splits a frame's publish → receive interval at the moment the receiver became idle (done
/// with its previous frame): `(queue wait, transport)` with queue wait = `max(0, idle − sent)`
/// and transport = `received − max(sent, idle)`. A frame sent while the receiver was idle has
/// no queue wait and its transport includes the event wake-up; a frame that had to wait has its
/// waiting time counted as queue wait only. The two add up to `received − sent` (when the
/// stamps are ordered), so nothing is hidden or counted twice.
pub fn split_transport(sent_ns: u64, idle_ns: u64, received_ns: u64) -> (u64, u64) {
    let start = sent_ns.max(idle_ns);
    (elapsed_ns(sent_ns, start), elapsed_ns(start, received_ns))
}

/// A timed stage of the pipeline.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
#[repr(u32)]
pub enum Stage {
    /// Image file read and decoded into the frame buffer (ingest).
    Decode = 0,
    /// Frame sample published (ingest).
    FramePublish = 1,
    /// A published frame waiting in the extractor's queue while the extractor was still busy
    /// with an earlier frame: `max(0, extractor idle − frame sent)` (extractor).
    QueueWait = 2,
    /// Frame publish → receipt in another process (extractor), across shared memory, from the
    /// later of "frame sent" and "extractor idle" to "received": the shared-memory hop and, for
    /// a frame that found the extractor idle, its event wake-up. Never includes queueing.
    Transport = 3,
    /// Resize, crop, mean subtraction (extractor).
    Preprocess = 4,
    /// CNN forward pass (extractor).
    Forward = 5,
    /// Descriptor sample published (extractor).
    DescriptorPublish = 6,
    /// Descriptor appended to the map and its file (mapper).
    IndexInsert = 7,
    /// Loop-closure / query search (mapper).
    Search = 8,
    /// Frame published → loop-closure decision published (mapper): the frame's whole latency,
    /// queue wait included.
    EndToEnd = 9,
}

impl Stage {
    /// Number of stages.
    pub const COUNT: usize = 10;
    /// Every stage, in pipeline order.
    pub const ALL: [Stage; Stage::COUNT] = [
        Stage::Decode,
        Stage::FramePublish,
        Stage::QueueWait,
        Stage::Transport,
        Stage::Preprocess,
        Stage::Forward,
        Stage::DescriptorPublish,
        Stage::IndexInsert,
        Stage::Search,
        Stage::EndToEnd,
    ];

    /// Machine name (`frame_publish`), as in configs and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Decode => "decode",
            Stage::FramePublish => "frame_publish",
            Stage::QueueWait => "queue_wait",
            Stage::Transport => "transport",
            Stage::Preprocess => "preprocess",
            Stage::Forward => "forward",
            Stage::DescriptorPublish => "descriptor_publish",
            Stage::IndexInsert => "index_insert",
            Stage::Search => "search",
            Stage::EndToEnd => "end_to_end",
        }
    }

    /// Human name (`frame publish`), as in tables.
    pub fn display_name(self) -> &'static str {
        match self {
            Stage::Decode => "decode",
            Stage::FramePublish => "frame publish",
            Stage::QueueWait => "queue wait",
            Stage::Transport => "transport",
            Stage::Preprocess => "preprocess",
            Stage::Forward => "CNN forward",
            Stage::DescriptorPublish => "descriptor publish",
            Stage::IndexInsert => "index insert",
            Stage::Search => "search",
            Stage::EndToEnd => "end-to-end",
        }
    }

    /// Position in [`Stage::ALL`] (= the `repr(u32)` value).
    pub fn index(self) -> usize {
        self as usize
    }

    /// The stage with this `repr(u32)` value.
    pub fn from_u32(v: u32) -> Option<Stage> {
        Stage::ALL.get(usize::try_from(v).ok()?).copied()
    }
}

impl fmt::Display for Stage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.display_name())
    }
}

/// A stage name that is not one of [`Stage::ALL`].
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error(
    "unknown stage {0:?}; stages are decode, frame_publish, queue_wait, transport, preprocess, forward, descriptor_publish, index_insert, search, end_to_end"
)]
pub struct UnknownStage(pub String);

impl FromStr for Stage {
    type Err = UnknownStage;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Stage::ALL
            .into_iter()
            .find(|st| st.name() == s || st.display_name() == s)
            .ok_or_else(|| UnknownStage(s.to_owned()))
    }
}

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

/// Every stage's summary plus the frame rate window: what a service sends to `dejavu stats`.
/// `#[repr(C)]`, fixed size (672 bytes), plain old data.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    serde::Serialize,
    serde::Deserialize,
    bytemuck::Pod,
    bytemuck::Zeroable,
)]
#[repr(C)]
pub struct StatsSnapshot {
    /// One summary per stage, indexed by [`Stage::index`] (count 0 = stage not timed here).
    pub stages: [StageSummary; Stage::COUNT],
    /// Frames counted by [`StageHistograms::record_frame`].
    pub frames: u64,
    /// [`now_ns`] of the first counted frame (0 = none).
    pub first_frame_ns: u64,
    /// [`now_ns`] of the last counted frame.
    pub last_frame_ns: u64,
    /// [`now_ns`] when the snapshot was taken.
    pub taken_ns: u64,
}

impl StatsSnapshot {
    /// Frames per second between the first and last counted frame: `(frames − 1) / span`.
    /// `None` with fewer than two frames or a zero span.
    pub fn frames_per_second(&self) -> Option<f64> {
        frames_per_second(self.frames, self.first_frame_ns, self.last_frame_ns)
    }
    /// The summaries of stages with at least one sample.
    pub fn timed(&self) -> Vec<StageSummary> {
        self.stages.iter().copied().filter(|s| s.count > 0).collect()
    }
}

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

    /// The fixed-size summary of everything, stamped now.
    pub fn snapshot(&self) -> StatsSnapshot {
        let mut stages = [StageSummary::default(); Stage::COUNT];
        for (slot, st) in stages.iter_mut().zip(Stage::ALL) {
            *slot = self.summary(st);
        }
        StatsSnapshot {
            stages,
            frames: self.frames,
            first_frame_ns: self.first_frame_ns,
            last_frame_ns: self.last_frame_ns,
            taken_ns: now_ns(),
        }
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

impl StatsSnapshot {
    /// An all-zero snapshot.
    pub fn zeroed_value() -> Self {
        bytemuck::Zeroable::zeroed()
    }
}

/// [`render_table`] of the timed stages of `snapshot`, followed by a frames/s line.
pub fn render_summary(snapshot: &StatsSnapshot) -> String {
    let mut out = render_table(&snapshot.timed());
    match snapshot.frames_per_second() {
        Some(fps) => {
            let _ = writeln!(out, "\n{} frames, {fps:.2} frames/s", snapshot.frames);
        }
        None => {
            let _ = writeln!(out, "\n{} frames", snapshot.frames);
        }
    }
    out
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
        let snap = a.snapshot();
        assert_eq!(snap.frames_per_second(), a.frames_per_second());
        assert_eq!(snap.timed().len(), 2);
        assert_eq!(snap.stages[Stage::Search.index()].stage(), Some(Stage::Search));
        a.reset();
        assert_eq!(a.count(Stage::Transport), 0);
        assert_eq!(a.frames_per_second(), None);
    }

    #[test]
    fn snapshot_layout_is_fixed_and_round_trips() {
        assert_eq!(std::mem::size_of::<StageSummary>(), 64);
        assert_eq!(std::mem::size_of::<StatsSnapshot>(), 64 * Stage::COUNT + 32);
        let mut h = StageHistograms::new();
        h.record_ns(Stage::Decode, 1234);
        let snap = h.snapshot();
        let bytes: &[u8] = bytemuck::bytes_of(&snap);
        let back: StatsSnapshot = bytemuck::pod_read_unaligned(bytes);
        assert_eq!(back, snap);
        let json = serde_json::to_string(&snap).unwrap_or_default();
        let again: StatsSnapshot =
            serde_json::from_str(&json).unwrap_or(StatsSnapshot::zeroed_value());
        assert_eq!(again, snap);
    }

    #[test]
    fn stage_names_round_trip() {
        for st in Stage::ALL {
            assert_eq!(st.name().parse::<Stage>(), Ok(st));
            assert_eq!(st.display_name().parse::<Stage>(), Ok(st));
            assert_eq!(Stage::from_u32(st as u32), Some(st));
        }
        assert!("warp".parse::<Stage>().is_err());
        assert_eq!(Stage::from_u32(10), None);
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
        let mut snap = h.snapshot();
        snap.frames = 11;
        snap.first_frame_ns = 1_000_000_000;
        snap.last_frame_ns = 3_000_000_000;
        let text = render_summary(&snap);
        assert!(
            text.contains("| transport |") && text.ends_with("11 frames, 5.00 frames/s\n"),
            "{text}"
        );
        assert_eq!(format_ns(2_410_000_000), "2.41 s");
    }

    #[test]
    fn log_filter_precedence_and_errors() {
        assert_eq!(log_filter(None, None).map(|f| f.to_string()).ok().as_deref(), Some("info"));
        assert_eq!(
            log_filter(Some("debug"), Some("warn")).map(|f| f.to_string()).ok().as_deref(),
            Some("debug")
        );
        assert_eq!(
            log_filter(Some(" "), Some("warn")).map(|f| f.to_string()).ok().as_deref(),
            Some("warn")
        );
        match log_filter(Some("dejavu=notalevel"), None) {
            Err(e @ TelemetryError::BadFilter { var: "DEJAVU_LOG", .. }) => {
                assert!(e.to_string().contains("notalevel"))
            }
            other => panic!("expected BadFilter, got {other:?}"),
        }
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

    #[test]
    fn transport_is_split_at_the_idle_stamp() {
        // extractor idle before the frame was sent: all transport (wake-up), no wait
        assert_eq!(split_transport(1_000, 400, 1_050), (0, 50));
        // frame sent while the extractor was busy until 9_000: the wait is queue wait
        assert_eq!(split_transport(1_000, 9_000, 9_004), (8_000, 4));
        let (w, t) = split_transport(1_000, 9_000, 9_004);
        assert_eq!(w + t, 8_004);
        // unordered stamps never underflow
        assert_eq!(split_transport(1_000, 0, 900), (0, 0));
    }

    #[test]
    fn monotonic_clock_advances() {
        let a = now_ns();
        std::thread::sleep(Duration::from_millis(2));
        let b = now_ns();
        assert!(b > a);
        assert!(elapsed_ns(a, b) >= 2_000_000);
        assert_eq!(elapsed_ns(b, a), 0);
    }

    /// Child side of `clock_is_shared_across_processes`: prints a stamp when asked to.
    #[test]
    fn clock_child() {
        if std::env::var_os("DEJAVU_TELEMETRY_CLOCK_CHILD").is_some() {
            println!("STAMP={}", now_ns());
        }
    }

    #[test]
    fn clock_is_shared_across_processes() {
        let exe = std::env::current_exe().expect("test binary path");
        let before = now_ns();
        let out = std::process::Command::new(exe)
            .args(["--exact", "tests::clock_child", "--nocapture", "--test-threads=1"])
            .env("DEJAVU_TELEMETRY_CLOCK_CHILD", "1")
            .output()
            .expect("run child");
        let after = now_ns();
        let text = String::from_utf8_lossy(&out.stdout);
        let stamp: u64 = text
            .split("STAMP=")
            .nth(1)
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("child printed no stamp: {text}"));
        assert!(before <= stamp && stamp <= after, "{before} <= {stamp} <= {after}");
    }
}
