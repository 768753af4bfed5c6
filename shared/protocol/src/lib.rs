//! # dejavu-protocol
//!
//! The one place that defines how dejavu's processes talk over iceoryx2:
//!
//! * [`names`]: every service name, derived from a configurable prefix so that test runs and
//!   several pipelines on one machine are isolated from each other;
//! * [`messages`]: the `#[repr(C)]` message headers (each with [`PROTOCOL_VERSION`]) that travel
//!   as iceoryx2 user headers in front of `[u8]` pixel or `[f32]` descriptor slices;
//! * [`events`]: every event id of the event services (credits, resets, map updates);
//! * [`endpoint`]: what a process needs to connect to a pipeline (its prefix, its iceoryx2
//!   configuration file and its service settings, [`TransportConfig`]), and the `[system]` and
//!   `[transport]` tables of a pipeline's config file it comes from ([`Endpoint::load`]);
//! * [`ports`]: open/create helpers used by every process, so that service settings (buffer
//!   sizes, history, maximum slice lengths, port counts) cannot diverge between processes.
//!
//! The rest of the pipeline's configuration file (sources, model, mapper) is dejavu-config's;
//! its `Config::endpoint` gives the same [`Endpoint`] as [`Endpoint::load`] of the file.
//!
//! A process that opens a service with other settings or payload types than the ones here fails
//! at open time (iceoryx2 reports `IncompatibleTypes` / `DoesNotSupportRequestedAmountOf...`); a
//! message whose header carries another protocol version is refused with
//! [`ProtocolError::VersionMismatch`].

pub mod endpoint;
pub mod events;
pub mod messages;
pub mod names;
pub mod ports;
pub mod runtime;

pub use endpoint::{
    ConfigFileError, Endpoint, InvalidValue, SystemConfig, TransportConfig, read_config_file,
};
pub use events::{frame_events, update_event};
pub use messages::*;
pub use ports::{Ipc, Ports, PortsError};

/// Version of the message layouts in [`messages`]. Bump on any layout change.
/// 2: `DescriptorHeader::extractor_idle_ns` (transport split from queue wait).
/// 3: `prev_seq` and `generation` in frames, descriptors and acks; `MapAck::last_seq`; gap and
/// reset acks; `MapStats::duplicates`, `gaps`, `skipped`.
/// 4: `LoopClosure` carries the decision (status, sequence score, confidence, velocity, length,
/// matcher); rejected candidates on `{prefix}/candidates`.
pub const PROTOCOL_VERSION: u32 = 4;

/// The exit status of a service that stopped on an error no restart can fix (a missing source,
/// a layer the model lacks, an unwritable map folder): `dejavu up` does not restart it, stops the
/// pipeline at once and reports the service's last error line. 78 is sysexits' `EX_CONFIG`.
pub const EXIT_PERMANENT: u8 = 78;

/// A message that cannot be accepted.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ProtocolError {
    #[error("{what} seq {seq}: protocol version {got}, this build speaks version {expected}")]
    VersionMismatch { what: &'static str, seq: u64, got: u32, expected: u32 },
    #[error("frame seq {seq}: unknown pixel format code {code} (known: 1 = rgb8, 2 = gray8)")]
    UnknownPixelFormat { seq: u64, code: u32 },
    #[error(
        "frame seq {seq}: impossible size {width}x{height} ({format}) for a payload of {payload} bytes (limit {max} bytes)"
    )]
    FrameSize {
        seq: u64,
        width: u32,
        height: u32,
        format: &'static str,
        payload: usize,
        max: usize,
    },
    #[error("descriptor seq {seq} layer {layer}: dim {got}, expected {expected}")]
    DescriptorDim { seq: u64, layer: String, got: usize, expected: usize },
    #[error("descriptor seq {seq} layer {layer}: value {index} is not finite ({value})")]
    NotFinite { seq: u64, layer: String, index: usize, value: f32 },
    #[error("text '{text}' is {len} bytes, longer than the {max}-byte field")]
    TextTooLong { text: String, len: usize, max: usize },
    /// A field read from shared memory that cannot be right (an index past its count, unknown
    /// flag bits, a text that is not UTF-8, a count past its array): `what` names the message.
    #[error("{what} seq {seq}: {field}: {problem}")]
    BadField { what: &'static str, seq: u64, field: &'static str, problem: String },
}

/// CLOCK_MONOTONIC nanoseconds, comparable between processes (the stamps in every header).
pub use dejavu_telemetry::now_ns;
