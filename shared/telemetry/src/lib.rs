//! # dejavu-telemetry
//!
//! Telemetry: tracing set-up, per-stage latency histograms (hdrhistogram) and their report.
