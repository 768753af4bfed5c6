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

#![warn(missing_docs)]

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
/// 5: `LoopClosure::query_session` and `match_session` (map sessions) in place of its pads.
/// 6: `ACK_NOT_STORED` (a frame loop-tested but not stored: not a keyframe), `MapAck::last_seq`
/// counts such frames, `MapStats::not_stored`.
/// 7: the `lookahead` stage (the sequence matcher's decision latency) in the stage summaries.
/// 8: `MapStats::flags` (a pad before) with [`STATS_WRITE_BLOCKED`].
pub const PROTOCOL_VERSION: u32 = 8;

/// The exit status of a service that stopped on an error no restart can fix (a missing source,
/// a layer the model lacks, an unwritable map folder): `dejavu up` does not restart it, stops the
/// pipeline at once and reports the service's last error line. 78 is sysexits' `EX_CONFIG`.
pub const EXIT_PERMANENT: u8 = 78;

/// The exit status of ingest or the extractor stopped by a termination request (SIGINT,
/// SIGTERM) before its work was done (ingest: before the mapper acknowledged its traversal's
/// end; the extractor: before ingest said it is finished). 0 means the work is done, so a
/// service stopped alone must not exit 0: `dejavu up` restarts it like a crashed one (and it
/// goes on from the map's end). When `dejavu up` stops the pipeline it ignores the status.
pub const EXIT_STOPPED: u8 = 79;

/// A message that cannot be accepted.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ProtocolError {
    /// The message's header carries another [`PROTOCOL_VERSION`] than this build's.
    #[error("{what} seq {seq}: protocol version {got}, this build speaks version {expected}")]
    VersionMismatch {
        /// The kind of message (`frame`, `descriptor`, ...).
        what: &'static str,
        /// Its seq.
        seq: u64,
        /// The version it carries.
        got: u32,
        /// This build's version.
        expected: u32,
    },
    /// A frame's pixel format code is none of [`PixelFormat`]'s.
    #[error("frame seq {seq}: unknown pixel format code {code} (known: 1 = rgb8, 2 = gray8)")]
    UnknownPixelFormat {
        /// The frame's seq.
        seq: u64,
        /// The code it carries.
        code: u32,
    },
    /// A frame's width and height do not fit its payload or the configured limit.
    #[error(
        "frame seq {seq}: impossible size {width}x{height} ({format}) for a payload of {payload} bytes (limit {max} bytes)"
    )]
    FrameSize {
        /// The frame's seq.
        seq: u64,
        /// Its width in pixels.
        width: u32,
        /// Its height in pixels.
        height: u32,
        /// Its pixel format's name.
        format: &'static str,
        /// Its payload in bytes.
        payload: usize,
        /// The largest payload allowed (`transport.max_frame_*`).
        max: usize,
    },
    /// A descriptor's length is not the one expected for its layer.
    #[error("descriptor seq {seq} layer {layer}: dim {got}, expected {expected}")]
    DescriptorDim {
        /// The descriptor's seq.
        seq: u64,
        /// Its layer.
        layer: String,
        /// Its length.
        got: usize,
        /// The expected length.
        expected: usize,
    },
    /// A descriptor holds a NaN or an infinity.
    #[error("descriptor seq {seq} layer {layer}: value {index} is not finite ({value})")]
    NotFinite {
        /// The descriptor's seq.
        seq: u64,
        /// Its layer.
        layer: String,
        /// The position of the first value that is not finite.
        index: usize,
        /// That value.
        value: f32,
    },
    /// A text does not fit its fixed-size field.
    #[error("text '{text}' is {len} bytes, longer than the {max}-byte field")]
    TextTooLong {
        /// The text.
        text: String,
        /// Its length in bytes.
        len: usize,
        /// The field's capacity in bytes.
        max: usize,
    },
    /// A field read from shared memory that cannot be right (an index past its count, unknown
    /// flag bits, a text that is not UTF-8, a count past its array): `what` names the message.
    #[error("{what} seq {seq}: {field}: {problem}")]
    BadField {
        /// The kind of message.
        what: &'static str,
        /// Its seq.
        seq: u64,
        /// The field.
        field: &'static str,
        /// What is wrong with it.
        problem: String,
    },
}

/// CLOCK_MONOTONIC nanoseconds, comparable between processes (the stamps in every header).
pub use dejavu_telemetry::now_ns;
