//! # dejavu-telemetry
//!
//! Telemetry: tracing set-up, per-stage latency histograms (hdrhistogram) and their report.
//!
//! - [`init_tracing`]: one `tracing-subscriber` set-up for every dejavu process, filtered by
//!   `DEJAVU_LOG` (else `RUST_LOG`, else `info`).
//! - [`Stage`]: the pipeline stages that are timed, from decode to end-to-end.
//! - [`StageHistograms`]: one nanosecond-resolution histogram per stage, plus a frame counter
//!   for frames/s; [`StageHistograms::summary`] gives a stage's fixed-size `#[repr(C)]`
//!   [`StageSummary`] a service can send over shared memory to `dejavu stats`.
//! - [`render_table`]: the markdown latency table (stage | count | p50 | p90 | p99 | max | mean).
//! - [`error_chain`]: an error and its causes as one line, each cause once.
//! - [`now_ns`]: `CLOCK_MONOTONIC` in nanoseconds, comparable across processes on one machine
//!   (unlike `std::time::Instant`), for stamps carried in messages.

#![warn(missing_docs)]

mod clock;
mod error;
mod histograms;
mod logging;
mod report;
mod stage;
mod summary;

pub use clock::{elapsed_ns, now_ns, split_transport};
pub use error::TelemetryError;
pub use histograms::StageHistograms;
pub use logging::{init_tracing, log_filter};
pub use report::error_chain;
pub use stage::{Stage, UnknownStage};
pub use summary::{StageSummary, format_ns, render_table};
