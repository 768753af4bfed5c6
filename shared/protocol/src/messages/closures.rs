//! Loop-closure decisions: the message published for every tested frame, its status and
//! matcher codes.

use iceoryx2::prelude::ZeroCopySend;

use super::*;
use crate::ProtocolError;

/// Codes of [`LoopClosure::status`]: why a frame's best candidate was accepted or not. Codes
/// 0-3 are the sequence matcher's (`dejavu_sequence::Status`), the others the mapper's.
pub mod decision {
    /// Accepted: a loop closure (published on `{prefix}/closures`; every other code goes to
    /// `{prefix}/candidates`).
    pub const ACCEPTED: u32 = 0;
    /// Sequence matcher: the best sequence is not distinctive enough against the map's other
    /// places (confidence below `mapper.sequence.min_confidence`), or shorter than
    /// `mapper.sequence.min_length` frames.
    pub const LOW_CONFIDENCE: u32 = 1;
    /// Sequence matcher: the sequence is distinctive but its recent frames do not support it
    /// (`mapper.sequence.min_support_z`; typically the frames just after a loop ends).
    pub const NO_SEQUENCE_SUPPORT: u32 = 2;
    /// Sequence matcher: too few places outside the best's neighbourhood to tell chance from a
    /// match (the start of a run, a small map).
    pub const TOO_FEW_CANDIDATES: u32 = 3;
    /// No place to compare with: every earlier frame is inside the exclusion window
    /// (`mapper.exclude_window`); `match_seq` is [`NO_SEQ`](super::NO_SEQ).
    pub const INSIDE_EXCLUSION_WINDOW: u32 = 4;
    /// Single-frame rule: the nearest place is farther than `mapper.threshold`.
    pub const ABOVE_THRESHOLD: u32 = 5;

    /// Every code, in order.
    pub const ALL: [u32; 6] = [
        ACCEPTED,
        LOW_CONFIDENCE,
        NO_SEQUENCE_SUPPORT,
        TOO_FEW_CANDIDATES,
        INSIDE_EXCLUSION_WINDOW,
        ABOVE_THRESHOLD,
    ];

    /// A short lower-case name (`accepted`, `low_confidence`, ...).
    pub fn name(code: u32) -> &'static str {
        match code {
            ACCEPTED => "accepted",
            LOW_CONFIDENCE => "low_confidence",
            NO_SEQUENCE_SUPPORT => "no_sequence_support",
            TOO_FEW_CANDIDATES => "too_few_candidates",
            INSIDE_EXCLUSION_WINDOW => "inside_exclusion_window",
            ABOVE_THRESHOLD => "above_threshold",
            _ => "unknown",
        }
    }
}

/// Values of [`LoopClosure::matcher`]: the rule that decided (`mapper.matcher`).
pub mod matcher {
    /// The online sequence matcher (`dejavu-sequence`).
    pub const SEQUENCE: u32 = 1;
    /// The single-frame rule: nearest neighbour under `mapper.threshold`.
    pub const SINGLE: u32 = 2;

    /// `sequence`, `single` (or `unknown`).
    pub fn name(code: u32) -> &'static str {
        match code {
            SEQUENCE => "sequence",
            SINGLE => "single",
            _ => "unknown",
        }
    }
}

/// The loop-closure decision for one stored frame: frame `query_seq` revisits the place of
/// frame `match_seq` (when `status` is [`decision::ACCEPTED`], published on
/// `{prefix}/closures`), or the frame's best candidate and why it was rejected (published on
/// `{prefix}/candidates`). Every frame the mapper tests gets one message on one of the two.
///
/// Fields that a rule does not compute are 0: the single-frame rule fills `distance` only
/// (`confidence` is 1 for an accepted closure, 0 otherwise). Layout (160 bytes, align 8) is
/// checked by a test; bindings in other languages mirror it.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("dejavu::LoopClosure")]
pub struct LoopClosure {
    /// [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION) of the writer.
    pub version: u32,
    /// One of [`decision`].
    pub status: u32,
    /// The stored frame the decision is about (its seq in the map: its session's first seq
    /// plus its frame number in the session's traversal).
    pub query_seq: u64,
    /// The matched (or best rejected) place's seq; [`NO_SEQ`] when there was none.
    pub match_seq: u64,
    /// Raw single-frame Euclidean distance between the two L2-normalised descriptors.
    pub distance: f32,
    /// Sequence score of the best path ending at the place: its frames' z-scored distances,
    /// exponentially weighted over `mapper.sequence.length` frames (lower is better; 0 is an
    /// average place).
    pub score: f32,
    /// Normalised confidence in [0, 1]: `exp(-E)`, E the expected number of the map's places
    /// that would score as well by chance (the sequence matcher calibrates it on the map
    /// itself; accepted at `mapper.sequence.min_confidence`).
    pub confidence: f64,
    /// `ln E`: the ranking key behind `confidence`, finite where `confidence` rounds to 1
    /// (lower is more certain).
    pub log_expected_false: f64,
    /// Estimated velocity: places advanced per frame along the matched path (1 = the speed of
    /// the earlier pass; 0 = stopped).
    pub velocity: f32,
    /// Frames of the matched path behind the decision (the sequence length used).
    pub length: u32,
    /// How many null standard deviations the sequence score lies below the scores of the
    /// places that cannot be the match.
    pub z: f32,
    /// How many null standard deviations the path's recent support (its last
    /// `mapper.sequence.support_length` frames) lies below that of the other places' paths.
    pub support_z: f32,
    /// One of [`matcher`].
    pub matcher: u32,
    /// The map session the query frame belongs to (its id in the map's session table:
    /// `dejavu map info`).
    pub query_session: u32,
    /// The query frame's timestamp ([`FrameHeader::stamp_ns`]).
    pub query_stamp_ns: u64,
    /// The matched frame's timestamp.
    pub match_stamp_ns: u64,
    /// When the query frame was published by ingest.
    pub frame_sent_ns: u64,
    /// Stamped right before this message was sent.
    pub sent_ns: u64,
    /// The layer the map holds.
    pub layer: Name,
    /// The map session of the matched (or best rejected) place; [`NO_SESSION`] when there was
    /// none. Another than `query_session`: a closure across sessions ([`LoopClosure::cross_session`]).
    pub match_session: u32,
}

/// [`LoopClosure::match_session`] when no place was matched.
pub const NO_SESSION: u32 = u32::MAX;

impl LoopClosure {
    /// Refuses another [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION).
    pub fn check_version(&self) -> Result<(), ProtocolError> {
        check("closure", self.query_seq, self.version)
    }
    /// Whether this is an accepted loop closure.
    pub fn is_accepted(&self) -> bool {
        self.status == decision::ACCEPTED
    }
    /// The status's name ([`decision::name`]).
    pub fn status_name(&self) -> &'static str {
        decision::name(self.status)
    }
    /// The place matched (or best rejected), `None` when there was none.
    pub fn matched(&self) -> Option<u64> {
        (self.match_seq != NO_SEQ).then_some(self.match_seq)
    }
    /// Whether the matched place is of another map session than the query frame (a revisit
    /// of a place seen in an earlier run).
    pub fn cross_session(&self) -> bool {
        self.match_seq != NO_SEQ
            && self.match_session != NO_SESSION
            && self.match_session != self.query_session
    }
    /// Checks version, the status and matcher codes and the layer name.
    pub fn validate(&self) -> Result<(), ProtocolError> {
        self.check_version()?;
        let (what, seq) = ("closure", self.query_seq);
        if !decision::ALL.contains(&self.status) {
            return Err(bad_field(
                what,
                seq,
                "status",
                format_args!("unknown code {}", self.status),
            ));
        }
        if ![matcher::SEQUENCE, matcher::SINGLE].contains(&self.matcher) {
            return Err(bad_field(
                what,
                seq,
                "matcher",
                format_args!("unknown code {}", self.matcher),
            ));
        }
        check_text(what, seq, "layer", &self.layer)?;
        Ok(())
    }
}
