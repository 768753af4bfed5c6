//! Responses: the matches, the status, the map's statistics and the stage summaries.

use iceoryx2::prelude::ZeroCopySend;

use super::*;
use crate::{PROTOCOL_VERSION, ProtocolError};

/// One match in a response.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("dejavu::Match")]
pub struct Match {
    /// The matched frame's seq.
    pub seq: u64,
    /// Its timestamp ([`FrameHeader::stamp_ns`]).
    pub stamp_ns: u64,
    /// Euclidean distance between the two descriptors.
    pub distance: f32,
    /// Zero (alignment).
    pub _pad: u32,
}

/// Status codes of a [`ResponseHeader`].
pub mod status {
    /// The query was answered.
    pub const OK: u32 = 0;
    /// The request is malformed (unknown kind, `k` out of range, bad `dim`).
    pub const BAD_REQUEST: u32 = 1;
    /// The map holds no frame with the seq asked for.
    pub const UNKNOWN_SEQ: u32 = 2;
    /// The descriptor's length is not the map's dimension.
    pub const WRONG_DIM: u32 = 3;
    /// The descriptor holds a NaN or an infinity.
    pub const NOT_FINITE: u32 = 4;
    /// The request speaks another protocol version.
    pub const VERSION: u32 = 5;
    /// The mapper failed to answer (its message says why).
    pub const INTERNAL: u32 = 6;

    /// Whether `code` is one of the codes above.
    pub fn is_known(code: u32) -> bool {
        code <= INTERNAL
    }

    /// The name of a status code in messages (`"unknown status"` for an unknown one).
    pub fn name(code: u32) -> &'static str {
        match code {
            OK => "ok",
            BAD_REQUEST => "bad request",
            UNKNOWN_SEQ => "unknown seq",
            WRONG_DIM => "wrong dim",
            NOT_FINITE => "not finite",
            VERSION => "protocol version",
            INTERNAL => "internal error",
            _ => "unknown status",
        }
    }
}

/// Maximum number of stage summaries a stats response carries.
pub const MAX_STAGES: usize = 16;
const _: () = assert!(dejavu_telemetry::Stage::COUNT <= MAX_STAGES);

/// Latency summary of one stage, in nanoseconds: the wire twin of
/// [`dejavu_telemetry::StageSummary`] (same fields).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("dejavu::StageStat")]
pub struct StageStat {
    /// [`dejavu_telemetry::Stage`] as `u32`.
    pub stage: u32,
    /// Zero (alignment).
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

impl From<dejavu_telemetry::StageSummary> for StageStat {
    fn from(s: dejavu_telemetry::StageSummary) -> Self {
        Self {
            stage: s.stage,
            reserved: 0,
            count: s.count,
            min_ns: s.min_ns,
            p50_ns: s.p50_ns,
            p90_ns: s.p90_ns,
            p99_ns: s.p99_ns,
            max_ns: s.max_ns,
            mean_ns: s.mean_ns,
        }
    }
}

impl From<StageStat> for dejavu_telemetry::StageSummary {
    fn from(s: StageStat) -> Self {
        Self {
            stage: s.stage,
            reserved: 0,
            count: s.count,
            min_ns: s.min_ns,
            p50_ns: s.p50_ns,
            p90_ns: s.p90_ns,
            p99_ns: s.p99_ns,
            max_ns: s.max_ns,
            mean_ns: s.mean_ns,
        }
    }
}

/// [`MapStats::flags`]: the map file refuses the mapper's writes (the disk full, the file-size
/// limit, an I/O error). The mapper holds the frame it could not store (not acknowledged) and
/// the decisions whose links it could not write, takes no more descriptors, and tries again
/// every second; the map's places are all still there and queries are answered.
pub const STATS_WRITE_BLOCKED: u32 = 1;

/// Map statistics, filled in every response.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("dejavu::MapStats")]
pub struct MapStats {
    /// Records in the map (including those reloaded from the file).
    pub frames: u64,
    /// Loop closures published by this mapper process.
    pub closures: u64,
    /// Descriptors refused (wrong dim, NaN, version) by this mapper process.
    pub rejected: u64,
    /// Descriptors received by this mapper process.
    pub received: u64,
    /// Descriptor length of the map's records.
    pub dim: u32,
    /// [`STATS_WRITE_BLOCKED`] while the map file refuses the mapper's writes, else 0.
    pub flags: u32,
    /// The smallest seq in the map (0 when it is empty).
    pub first_seq: u64,
    /// The highest seq in the map (0 when it is empty).
    pub last_seq: u64,
    /// Frames per second through the mapper (first to last received).
    pub frames_per_s: f64,
    /// The model the map's descriptors come from.
    pub model: Name,
    /// The layer the map holds.
    pub layer: Name,
    /// Descriptors of seqs the map already held, acknowledged as duplicates (replays, re-sends).
    pub duplicates: u64,
    /// Descriptors refused because a frame before them was missing ([`ACK_GAP`]); the producer
    /// sends them again, so these are not losses.
    pub gaps: u64,
    /// Seqs the source skipped (unreadable images, a live source's dropped frames), counted
    /// from the stored frames' `prev_seq`: the frames this map will never hold.
    pub skipped: u64,
    /// Frames received, loop-tested and not stored because they differed too little from the
    /// last stored place (not keyframes, [`ACK_NOT_STORED`]), by this mapper process.
    pub not_stored: u64,
}

impl MapStats {
    /// Whether the map file refuses the mapper's writes ([`STATS_WRITE_BLOCKED`]).
    pub fn write_blocked(&self) -> bool {
        self.flags & STATS_WRITE_BLOCKED != 0
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("dejavu::ResponseHeader")]
/// The response header of a query: its status, a message on error, the map's statistics and the stage summaries.
pub struct ResponseHeader {
    /// [`PROTOCOL_VERSION`] of the writer.
    pub version: u32,
    /// One of [`status`].
    pub status: u32,
    /// Why the query failed (empty when `status` is [`status::OK`]).
    pub message: Text,
    /// The map's statistics at the time of the answer.
    pub stats: MapStats,
    /// Filled entries of `stages`.
    pub stage_count: u32,
    /// Zero (alignment).
    pub _pad: u32,
    /// Per-stage latency summaries (the first `stage_count`).
    pub stages: [StageStat; MAX_STAGES],
}

impl ResponseHeader {
    /// A successful response of this protocol version.
    pub fn ok() -> Self {
        Self { version: PROTOCOL_VERSION, ..Default::default() }
    }
    /// A failed response with `status` and `message` (cut to fit [`Text`]).
    pub fn error(status: u32, message: &str) -> Self {
        Self {
            version: PROTOCOL_VERSION,
            status,
            message: Text::truncated(message),
            ..Default::default()
        }
    }
    /// Refuses another [`PROTOCOL_VERSION`].
    pub fn check_version(&self) -> Result<(), ProtocolError> {
        check("response", 0, self.version)
    }
    /// The filled stage summaries; a `stage_count` past the array reads as all of it (see
    /// [`ResponseHeader::try_stages`]).
    pub fn stages(&self) -> &[StageStat] {
        self.try_stages().unwrap_or(&self.stages)
    }
    /// The first `stage_count` stage summaries, or an error when the count is past the array.
    pub fn try_stages(&self) -> Result<&[StageStat], ProtocolError> {
        self.stages.get(..self.stage_count as usize).ok_or_else(|| {
            bad_field(
                "response",
                0,
                "stage_count",
                format_args!("{} is more than the {MAX_STAGES} slots", self.stage_count),
            )
        })
    }
    /// Checks version, status, message text, the map's names, `stage_count` and every filled
    /// stage's code.
    pub fn validate(&self) -> Result<(), ProtocolError> {
        self.check_version()?;
        let what = "response";
        if !status::is_known(self.status) {
            return Err(bad_field(what, 0, "status", format_args!("unknown code {}", self.status)));
        }
        check_text(what, 0, "message", &self.message)?;
        check_text(what, 0, "stats.model", &self.stats.model)?;
        check_text(what, 0, "stats.layer", &self.stats.layer)?;
        for (i, s) in self.try_stages()?.iter().enumerate() {
            if dejavu_telemetry::Stage::from_u32(s.stage).is_none() {
                return Err(bad_field(
                    what,
                    0,
                    "stages",
                    format_args!("entry {i}: unknown stage code {}", s.stage),
                ));
            }
        }
        Ok(())
    }
}
