//! The plain C structs and constants of the ABI, and their conversion from the wire types (which
//! never cross the boundary themselves).

use std::ffi::c_char;

use dejavu_protocol::{LoopClosure, MapStats, Match, PROTOCOL_VERSION};
use dejavu_telemetry::StageSummary;

/// Capacity of every text field (layer, model, stage name), the terminating NUL included: a
/// field always holds a NUL-terminated UTF-8 string, cut at a character boundary if longer.
pub const DEJAVU_TEXT_CAPACITY: usize = 64;
/// Most stage summaries a `dejavu_map_stats` carries.
pub const DEJAVU_MAX_STAGES: usize = 16;
const _: () = assert!(DEJAVU_MAX_STAGES >= dejavu_protocol::MAX_STAGES);
/// `match_seq` of a decision that found no place (`UINT64_MAX`).
pub const DEJAVU_NO_SEQ: u64 = u64::MAX;

/// `dejavu_closure.status`: an accepted loop closure.
pub const DEJAVU_DECISION_ACCEPTED: u32 = 0;
/// Rejected: the confidence stayed under `mapper.sequence.min_confidence`.
pub const DEJAVU_DECISION_LOW_CONFIDENCE: u32 = 1;
/// Rejected: the sequence's recent frames do not support the match.
pub const DEJAVU_DECISION_NO_SEQUENCE_SUPPORT: u32 = 2;
/// Rejected: too few places to calibrate on yet.
pub const DEJAVU_DECISION_TOO_FEW_CANDIDATES: u32 = 3;
/// Rejected: the only candidates are inside the exclusion window (recent frames).
pub const DEJAVU_DECISION_INSIDE_EXCLUSION_WINDOW: u32 = 4;
/// Rejected (single-frame rule): the nearest place is farther than `mapper.threshold`.
pub const DEJAVU_DECISION_ABOVE_THRESHOLD: u32 = 5;

/// `dejavu_closure.matcher`: the online sequence matcher (`mapper.matcher = "sequence"`).
pub const DEJAVU_MATCHER_SEQUENCE: u32 = 1;
/// `dejavu_closure.matcher`: the single-frame distance threshold (`mapper.matcher = "single"`).
pub const DEJAVU_MATCHER_SINGLE: u32 = 2;

/// A loop-closure decision of the mapper: frame `query_seq` revisits place `match_seq`.
///
/// Fields that the pipeline's rule does not compute are 0: the single-frame rule fills
/// `distance` only (`confidence` is 1 for an accepted closure).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DejavuClosure {
    /// The new frame's seq (its position in the source's traversal).
    pub query_seq: u64,
    /// The revisited place's seq; `DEJAVU_NO_SEQ` when there was none.
    pub match_seq: u64,
    /// One of `DEJAVU_DECISION_*` (closures are always `DEJAVU_DECISION_ACCEPTED`).
    pub status: u32,
    /// One of `DEJAVU_MATCHER_*`.
    pub matcher: u32,
    /// Euclidean distance between the two frames' L2-normalised descriptors.
    pub distance: f32,
    /// Sequence score of the best path ending at the place (lower is better, 0 is an average
    /// place).
    pub score: f32,
    /// Confidence in [0, 1], calibrated on the map (`exp(-E)`, E the expected number of places
    /// that would score as well by chance).
    pub confidence: f64,
    /// `ln E`, finite where `confidence` rounds to 1 (lower is more certain).
    pub log_expected_false: f64,
    /// Places advanced per frame along the matched path (1 = the earlier pass's speed).
    pub velocity: f32,
    /// Frames of the matched path behind the decision.
    pub length: u32,
    /// Null standard deviations the sequence score lies below the other places' scores.
    pub z: f32,
    /// Null standard deviations the path's recent support lies below the other places'.
    pub support_z: f32,
    /// The query frame's stamp (source time, nanoseconds).
    pub query_stamp_ns: u64,
    /// The matched frame's stamp (source time, nanoseconds).
    pub match_stamp_ns: u64,
    /// CLOCK_MONOTONIC nanoseconds when ingest published the query frame.
    pub frame_sent_ns: u64,
    /// CLOCK_MONOTONIC nanoseconds when the mapper sent this decision.
    pub sent_ns: u64,
    /// The descriptor layer the map is built on (e.g. `"pool5"`).
    pub layer: [c_char; DEJAVU_TEXT_CAPACITY],
    /// The map session of the query frame (its id in the map's session table).
    pub query_session: u32,
    /// The map session of the matched place; `DEJAVU_NO_SESSION` when there was none.
    pub match_session: u32,
    /// 1 when the matched place is of another session than the query frame (a place seen in
    /// an earlier run), else 0.
    pub cross_session: u32,
}

/// `dejavu_closure.match_session` when no place was matched.
pub const DEJAVU_NO_SESSION: u32 = u32::MAX;

/// One answer of a query: a stored frame and its distance to the query.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DejavuMatch {
    /// The stored frame's seq.
    pub seq: u64,
    /// The stored frame's stamp (source time, nanoseconds).
    pub stamp_ns: u64,
    /// Euclidean distance between the L2-normalised descriptors (0 = identical).
    pub distance: f32,
}

/// The latency summary of one pipeline stage, in nanoseconds.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DejavuStage {
    /// The stage's name (`"decode"`, `"forward"`, `"search"`, `"end_to_end"`, ...).
    pub name: [c_char; DEJAVU_TEXT_CAPACITY],
    /// Samples summarised.
    pub count: u64,
    pub min_ns: u64,
    pub p50_ns: u64,
    pub p90_ns: u64,
    pub p99_ns: u64,
    pub max_ns: u64,
    pub mean_ns: f64,
}

/// The map's statistics, sent by the mapper with every answer.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DejavuMapStats {
    /// Frames in the map (including those reloaded from its file).
    pub frames: u64,
    /// Loop closures published by this mapper process.
    pub closures: u64,
    /// Descriptors refused (wrong dimension, NaN, protocol version).
    pub rejected: u64,
    /// Descriptors received by this mapper process.
    pub received: u64,
    /// Descriptors of frames the map already held (replays, re-sends).
    pub duplicates: u64,
    /// Descriptors refused because a frame before them was missing (sent again, not lost).
    pub gaps: u64,
    /// Seqs the source skipped (unreadable images, a live source's dropped frames).
    pub skipped: u64,
    /// Frames loop-tested but not stored (not keyframes) by this mapper process.
    pub not_stored: u64,
    /// Lowest and highest seq stored.
    pub first_seq: u64,
    pub last_seq: u64,
    /// Frames per second through the mapper (first to last received).
    pub frames_per_s: f64,
    /// Descriptor dimension: the length `dejavu_query_descriptor` takes.
    pub dim: u32,
    /// Entries of `stages` filled.
    pub stage_count: u32,
    /// 1 while the map file refuses the mapper's writes (the disk full): it holds the frame it
    /// could not store, takes no more descriptors and tries again every second; else 0.
    pub write_blocked: u32,
    /// The model and layer the map's descriptors come from.
    pub model: [c_char; DEJAVU_TEXT_CAPACITY],
    pub layer: [c_char; DEJAVU_TEXT_CAPACITY],
    /// Per-stage latency summaries, the first `stage_count` filled (by `dejavu_stats`; a query's
    /// answer may carry none).
    pub stages: [DejavuStage; DEJAVU_MAX_STAGES],
}

/// `s` as a NUL-terminated C string in a fixed field, cut at a character boundary.
fn text(s: &str) -> [c_char; DEJAVU_TEXT_CAPACITY] {
    let mut end = s.len().min(DEJAVU_TEXT_CAPACITY - 1);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    let mut out = [0 as c_char; DEJAVU_TEXT_CAPACITY];
    for (o, &b) in out.iter_mut().zip(&s.as_bytes()[..end]) {
        *o = b as c_char;
    }
    out
}

impl From<&LoopClosure> for DejavuClosure {
    fn from(c: &LoopClosure) -> Self {
        Self {
            query_seq: c.query_seq,
            match_seq: c.match_seq,
            status: c.status,
            matcher: c.matcher,
            distance: c.distance,
            score: c.score,
            confidence: c.confidence,
            log_expected_false: c.log_expected_false,
            velocity: c.velocity,
            length: c.length,
            z: c.z,
            support_z: c.support_z,
            query_stamp_ns: c.query_stamp_ns,
            match_stamp_ns: c.match_stamp_ns,
            frame_sent_ns: c.frame_sent_ns,
            sent_ns: c.sent_ns,
            layer: text(c.layer.as_str()),
            query_session: c.query_session,
            match_session: c.match_session,
            cross_session: u32::from(c.cross_session()),
        }
    }
}

impl From<&Match> for DejavuMatch {
    fn from(m: &Match) -> Self {
        Self { seq: m.seq, stamp_ns: m.stamp_ns, distance: m.distance }
    }
}

impl From<&StageSummary> for DejavuStage {
    fn from(s: &StageSummary) -> Self {
        let name = dejavu_telemetry::Stage::from_u32(s.stage).map_or("unknown", |st| st.name());
        Self {
            name: text(name),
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

impl DejavuMapStats {
    /// The C view of a reply's statistics and stage summaries.
    pub fn new(s: &MapStats, stages: &[StageSummary]) -> Self {
        let empty = DejavuStage {
            name: [0; DEJAVU_TEXT_CAPACITY],
            count: 0,
            min_ns: 0,
            p50_ns: 0,
            p90_ns: 0,
            p99_ns: 0,
            max_ns: 0,
            mean_ns: 0.0,
        };
        let mut out = Self {
            frames: s.frames,
            closures: s.closures,
            rejected: s.rejected,
            received: s.received,
            duplicates: s.duplicates,
            gaps: s.gaps,
            skipped: s.skipped,
            not_stored: s.not_stored,
            first_seq: s.first_seq,
            last_seq: s.last_seq,
            frames_per_s: s.frames_per_s,
            dim: s.dim,
            stage_count: 0,
            write_blocked: u32::from(s.write_blocked()),
            model: text(s.model.as_str()),
            layer: text(s.layer.as_str()),
            stages: [empty; DEJAVU_MAX_STAGES],
        };
        for (o, st) in out.stages.iter_mut().zip(stages) {
            *o = st.into();
            out.stage_count += 1;
        }
        out
    }
}

/// The name of a `dejavu_closure.status` (`"accepted"`, `"low_confidence"`, ...); `"unknown"`
/// for another value. A static string: never null, never freed.
#[unsafe(no_mangle)]
pub extern "C" fn dejavu_decision_name(status: u32) -> *const c_char {
    let name: &'static std::ffi::CStr = match status {
        DEJAVU_DECISION_ACCEPTED => c"accepted",
        DEJAVU_DECISION_LOW_CONFIDENCE => c"low_confidence",
        DEJAVU_DECISION_NO_SEQUENCE_SUPPORT => c"no_sequence_support",
        DEJAVU_DECISION_TOO_FEW_CANDIDATES => c"too_few_candidates",
        DEJAVU_DECISION_INSIDE_EXCLUSION_WINDOW => c"inside_exclusion_window",
        DEJAVU_DECISION_ABOVE_THRESHOLD => c"above_threshold",
        _ => c"unknown",
    };
    name.as_ptr()
}

/// The wire protocol version this library speaks: a pipeline of another version refuses its
/// messages (`DEJAVU_ERR_PROTOCOL`).
#[unsafe(no_mangle)]
pub extern "C" fn dejavu_protocol_version() -> u32 {
    PROTOCOL_VERSION
}

#[cfg(test)]
mod tests {
    use super::*;
    use dejavu_protocol::{Name, decision, matcher};
    use std::ffi::CStr;

    #[test]
    fn constants_equal_the_protocol_s() {
        assert_eq!(DEJAVU_NO_SEQ, dejavu_protocol::NO_SEQ);
        assert_eq!(DEJAVU_NO_SESSION, dejavu_protocol::NO_SESSION);
        assert_eq!(DEJAVU_MATCHER_SEQUENCE, matcher::SEQUENCE);
        assert_eq!(DEJAVU_MATCHER_SINGLE, matcher::SINGLE);
        for code in decision::ALL {
            // SAFETY: static NUL-terminated strings.
            let ours = unsafe { CStr::from_ptr(dejavu_decision_name(code)) };
            assert_eq!(ours.to_str().ok(), Some(decision::name(code)), "decision {code}");
        }
        // SAFETY: as above.
        let unknown = unsafe { CStr::from_ptr(dejavu_decision_name(99)) };
        assert_eq!(unknown.to_str().ok(), Some("unknown"));
    }

    #[test]
    fn texts_are_nul_terminated_and_cut_at_a_character() {
        let long = "é".repeat(40);
        let t = text(&long);
        // SAFETY: `text` always leaves a NUL in the field.
        let s = unsafe { CStr::from_ptr(t.as_ptr()) }.to_str().map(str::to_owned);
        assert_eq!(s.as_deref(), Ok("é".repeat(31).as_str()));
        let c = LoopClosure { layer: Name::new("pool5").unwrap_or_default(), ..Default::default() };
        let d = DejavuClosure::from(&c);
        // SAFETY: as above.
        assert_eq!(unsafe { CStr::from_ptr(d.layer.as_ptr()) }.to_str(), Ok("pool5"));
    }
}
