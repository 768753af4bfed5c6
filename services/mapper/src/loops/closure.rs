//! The message of each decision: a `LoopClosure` with its status code, sessions and stamps.

use dejavu_index::Map;
use dejavu_protocol::{LoopClosure, NO_SEQ, NO_SESSION, PROTOCOL_VERSION, decision, matcher};
use dejavu_sequence::{Decision, Status};

/// The wire code of a sequence matcher status.
pub fn status_code(s: Status) -> u32 {
    match s {
        Status::Accepted => decision::ACCEPTED,
        Status::LowConfidence => decision::LOW_CONFIDENCE,
        Status::NoSequenceSupport => decision::NO_SEQUENCE_SUPPORT,
        Status::TooFewCandidates => decision::TOO_FEW_CANDIDATES,
    }
}

/// The id of the session `seq` belongs to (0 in a map without sessions).
pub(super) fn session_id(map: &Map, seq: u64) -> u32 {
    map.session_of(seq).map_or(0, |s| s.id)
}

/// A frame with no place to compare with (every earlier frame inside the exclusion window).
pub(super) fn nothing_to_match(map: &Map, seq: u64, matcher: u32) -> LoopClosure {
    LoopClosure {
        version: PROTOCOL_VERSION,
        status: decision::INSIDE_EXCLUSION_WINDOW,
        query_seq: seq,
        match_seq: NO_SEQ,
        log_expected_false: f64::INFINITY,
        matcher,
        query_session: session_id(map, seq),
        match_session: NO_SESSION,
        ..Default::default()
    }
}

/// The message of a sequence matcher decision for stored frame `seq`: its row's positions are
/// the map's insertion indices.
pub fn sequence(map: &Map, seq: u64, d: &Decision) -> LoopClosure {
    let Some(c) = d.best else { return nothing_to_match(map, seq, matcher::SEQUENCE) };
    let place = map.record_at(c.index);
    LoopClosure {
        version: PROTOCOL_VERSION,
        status: status_code(d.status),
        query_seq: seq,
        match_seq: place.map_or(NO_SEQ, |r| r.seq),
        distance: c.distance,
        score: c.score,
        confidence: c.confidence,
        log_expected_false: c.log_expected_false,
        velocity: c.velocity,
        length: c.length,
        z: c.z as f32,
        support_z: c.support_z as f32,
        matcher: matcher::SEQUENCE,
        match_stamp_ns: place.map_or(0, |r| r.timestamp_ns),
        query_session: session_id(map, seq),
        match_session: place.map_or(NO_SESSION, |r| r.session),
        ..Default::default()
    }
}

/// The message of the single-frame rule for stored frame `seq` and its nearest older frame.
pub(super) fn single(
    map: &Map,
    seq: u64,
    nearest: Option<dejavu_index::Match>,
    threshold: f32,
) -> LoopClosure {
    let Some(m) = nearest else { return nothing_to_match(map, seq, matcher::SINGLE) };
    let accepted = m.distance <= threshold;
    LoopClosure {
        version: PROTOCOL_VERSION,
        status: if accepted { decision::ACCEPTED } else { decision::ABOVE_THRESHOLD },
        query_seq: seq,
        match_seq: m.seq,
        distance: m.distance,
        confidence: if accepted { 1.0 } else { 0.0 },
        velocity: 0.0,
        length: 1,
        matcher: matcher::SINGLE,
        match_stamp_ns: m.timestamp_ns,
        query_session: session_id(map, seq),
        match_session: session_id(map, m.seq),
        ..Default::default()
    }
}
