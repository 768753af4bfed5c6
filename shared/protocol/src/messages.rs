//! Message layouts. Every header is `#[repr(C)]`, plain old data (no pointers, no Rust enums
//! whose discriminant could be invalid when read from shared memory), and starts with a
//! `version` field checked by the receiver with `check_version`.
//!
//! | service | payload | user header |
//! | --- | --- | --- |
//! | frames | `[u8]` pixels, row-major, `width * height * channels` bytes | [`FrameHeader`] |
//! | descriptors | `[f32]` one L2-normalised descriptor of `dim` values | [`DescriptorHeader`] |
//! | closures | [`LoopClosure`], accepted ones | none |
//! | candidates | [`LoopClosure`], rejected ones (status other than accepted) | none |
//! | acks | [`MapAck`] | none |
//! | query (request) | `[f32]` descriptor (only for [`QueryKind::ByDescriptor`]) | [`QueryHeader`] |
//! | query (response) | `[Match]` best matches, nearest first | [`ResponseHeader`] |
//!
//! Everything here is read from shared memory that another process wrote, so every field that
//! indexes or sizes something is checked before use: each header has a `validate` that refuses,
//! with a [`ProtocolError`] naming the message, its seq and the field, another version, unknown
//! flag bits, a size the payload does not match, an index past its count, a text that is not
//! UTF-8 or longer than its field, a count past its array, an unknown code. No accessor panics
//! or reads out of bounds on any bit pattern ([`FixedStr::as_str`], [`ResponseHeader::stages`]
//! fall back to a safe value; their `try_` twins say what is wrong).

use core::fmt;

use iceoryx2::prelude::ZeroCopySend;

use crate::{PROTOCOL_VERSION, ProtocolError};

/// A fixed-capacity UTF-8 string that can live in shared memory.
#[repr(C)]
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct FixedStr<const N: usize> {
    len: u32,
    bytes: [u8; N],
}

// SAFETY: plain old data, repr(C), no pointers.
unsafe impl<const N: usize> ZeroCopySend for FixedStr<N> {}

impl<const N: usize> Default for FixedStr<N> {
    fn default() -> Self {
        Self { len: 0, bytes: [0; N] }
    }
}

impl<const N: usize> FixedStr<N> {
    /// Copies `text`; an error when it does not fit.
    pub fn new(text: &str) -> Result<Self, ProtocolError> {
        let b = text.as_bytes();
        if b.len() > N {
            return Err(ProtocolError::TextTooLong { text: text.to_owned(), len: b.len(), max: N });
        }
        let mut s = Self::default();
        s.bytes[..b.len()].copy_from_slice(b);
        s.len = b.len() as u32;
        Ok(s)
    }

    /// Copies as much of `text` as fits, cutting at a character boundary (for error messages).
    pub fn truncated(text: &str) -> Self {
        let mut end = text.len().min(N);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        let mut s = Self::default();
        s.bytes[..end].copy_from_slice(&text.as_bytes()[..end]);
        s.len = end as u32;
        s
    }

    /// The text; invalid contents (a corrupt or hostile writer) read as `"<invalid>"`.
    pub fn as_str(&self) -> &str {
        self.try_as_str().unwrap_or("<invalid>")
    }

    /// The text, or why the field holds none: a length past the field, bytes that are not UTF-8.
    pub fn try_as_str(&self) -> Result<&str, TextError> {
        let Some(b) = self.bytes.get(..self.len as usize) else {
            return Err(TextError::TooLong { len: self.len, max: N });
        };
        core::str::from_utf8(b).map_err(|e| TextError::NotUtf8 { valid_up_to: e.valid_up_to() })
    }
}

/// Why a [`FixedStr`] read from shared memory holds no text.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum TextError {
    /// The stored length is past the field's capacity.
    #[error("length {len} is beyond the {max}-byte field")]
    TooLong {
        /// The stored length.
        len: u32,
        /// The field's capacity in bytes.
        max: usize,
    },
    /// The bytes are not UTF-8.
    #[error("not UTF-8 (valid up to byte {valid_up_to})")]
    NotUtf8 {
        /// The length of the longest valid UTF-8 prefix.
        valid_up_to: usize,
    },
}

impl<const N: usize> fmt::Debug for FixedStr<N> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

impl<const N: usize> fmt::Display for FixedStr<N> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Short names (model, layer).
pub type Name = FixedStr<48>;
/// Error texts in responses.
pub type Text = FixedStr<200>;

fn check(what: &'static str, seq: u64, got: u32) -> Result<(), ProtocolError> {
    if got == PROTOCOL_VERSION {
        Ok(())
    } else {
        Err(ProtocolError::VersionMismatch { what, seq, got, expected: PROTOCOL_VERSION })
    }
}

fn bad_field(
    what: &'static str,
    seq: u64,
    field: &'static str,
    problem: impl fmt::Display,
) -> ProtocolError {
    ProtocolError::BadField { what, seq, field, problem: problem.to_string() }
}

/// Refuses flag bits outside `known`.
fn check_flags(what: &'static str, seq: u64, flags: u32, known: u32) -> Result<(), ProtocolError> {
    let unknown = flags & !known;
    if unknown == 0 {
        Ok(())
    } else {
        Err(bad_field(
            what,
            seq,
            "flags",
            format_args!("unknown bits {unknown:#x} (known {known:#x})"),
        ))
    }
}

/// The text of a name field, or an error naming the field.
fn check_text<'a, const N: usize>(
    what: &'static str,
    seq: u64,
    field: &'static str,
    text: &'a FixedStr<N>,
) -> Result<&'a str, ProtocolError> {
    text.try_as_str().map_err(|e| bad_field(what, seq, field, e))
}

/// A frame's seq and predecessor: `seq` is not [`NO_SEQ`], and `prev_seq` is [`NO_SEQ`] or
/// lower than `seq` (the traversal goes forward).
fn check_seqs(what: &'static str, seq: u64, prev_seq: u64) -> Result<(), ProtocolError> {
    if seq == NO_SEQ {
        return Err(bad_field(what, seq, "seq", "is the reserved NO_SEQ value"));
    }
    if prev_seq != NO_SEQ && prev_seq >= seq {
        return Err(bad_field(
            what,
            seq,
            "prev_seq",
            format_args!("{prev_seq} is not before the frame's seq"),
        ));
    }
    Ok(())
}

/// Pixel layouts a frame may carry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    /// 3 bytes per pixel, R, G, B.
    Rgb8,
    /// 1 byte per pixel.
    Gray8,
}

impl PixelFormat {
    /// The code of this format in [`FrameHeader::pixel_format`].
    pub const fn code(self) -> u32 {
        match self {
            PixelFormat::Rgb8 => 1,
            PixelFormat::Gray8 => 2,
        }
    }
    /// The format of a code; `None` for an unknown one.
    pub const fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(PixelFormat::Rgb8),
            2 => Some(PixelFormat::Gray8),
            _ => None,
        }
    }
    /// Bytes per pixel.
    pub const fn channels(self) -> usize {
        match self {
            PixelFormat::Rgb8 => 3,
            PixelFormat::Gray8 => 1,
        }
    }
    /// The format's name in messages (`rgb8`, `gray8`).
    pub const fn name(self) -> &'static str {
        match self {
            PixelFormat::Rgb8 => "rgb8",
            PixelFormat::Gray8 => "gray8",
        }
    }
}

/// Flag bit: the last message of a finite stream (no payload); receivers drain and forward it.
pub const FLAG_END_OF_STREAM: u32 = 1;

/// "No seq": the predecessor of a traversal's first frame, the last seq of an empty map.
pub const NO_SEQ: u64 = u64::MAX;

/// In front of every frame's pixel slice.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("dejavu::FrameHeader")]
pub struct FrameHeader {
    /// [`PROTOCOL_VERSION`] of the writer.
    pub version: u32,
    /// [`FLAG_END_OF_STREAM`] or 0.
    pub flags: u32,
    /// Frame number, from 0, unique in a run (also across `loop` passes).
    pub seq: u64,
    /// When ingest started reading this frame (CLOCK_MONOTONIC ns): the frame's timestamp.
    pub stamp_ns: u64,
    /// Time spent decoding the image into the loaned sample.
    pub decode_ns: u64,
    /// Stamped right before `send()` (CLOCK_MONOTONIC ns); the receiver's transport latency is
    /// its receive time minus this.
    pub sent_ns: u64,
    /// Duration of the previous frame's `send()` call (a sender cannot carry its own).
    pub prev_publish_ns: u64,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// [`PixelFormat::code`].
    pub pixel_format: u32,
    /// Index of the source image (traversal order) for traceability.
    pub source_index: u32,
    /// The seq of the frame ingest published before this one in the traversal ([`NO_SEQ`] for
    /// the first): seqs between the two are none of the source's frames (an unreadable image),
    /// so the mapper can tell a frame lost on the way (a gap it refuses: [`ACK_GAP`]) from one
    /// the source skipped.
    pub prev_seq: u64,
    /// Ingest's traversal generation: a new value each time ingest rewinds (after a restart
    /// downstream or a gap) or starts; echoed in descriptors and acks.
    pub generation: u32,
    /// Zero; keeps the layout a multiple of 8 bytes.
    pub _reserved: u32,
}

impl FrameHeader {
    /// A frame `seq` of this protocol version, without predecessor ([`NO_SEQ`]); the rest zero.
    pub fn new(seq: u64) -> Self {
        Self { version: PROTOCOL_VERSION, seq, prev_seq: NO_SEQ, ..Default::default() }
    }
    /// The end-of-stream frame `seq` (no pixels).
    pub fn end_of_stream(seq: u64) -> Self {
        Self { flags: FLAG_END_OF_STREAM, ..Self::new(seq) }
    }
    /// Whether [`FLAG_END_OF_STREAM`] is set.
    pub fn is_end_of_stream(&self) -> bool {
        self.flags & FLAG_END_OF_STREAM != 0
    }
    /// Refuses another [`PROTOCOL_VERSION`].
    pub fn check_version(&self) -> Result<(), ProtocolError> {
        check("frame", self.seq, self.version)
    }
    /// Checks an end-of-stream frame: version, flags, seqs, and no pixels.
    pub fn validate_end_of_stream(&self, payload_len: usize) -> Result<(), ProtocolError> {
        self.check_version()?;
        check_flags("frame", self.seq, self.flags, FLAG_END_OF_STREAM)?;
        if !self.is_end_of_stream() {
            return Err(bad_field("frame", self.seq, "flags", "not an end of stream"));
        }
        check_seqs("frame", self.seq, self.prev_seq)?;
        if payload_len != 0 {
            return Err(bad_field(
                "frame",
                self.seq,
                "payload",
                format_args!("{payload_len} bytes in an end-of-stream frame"),
            ));
        }
        Ok(())
    }
    /// Checks version, flags, seqs, pixel format and that the payload holds exactly `width *
    /// height * channels` bytes, within `max_bytes`. Returns the pixel format.
    pub fn validate(
        &self,
        payload_len: usize,
        max_bytes: usize,
    ) -> Result<PixelFormat, ProtocolError> {
        self.check_version()?;
        check_flags("frame", self.seq, self.flags, FLAG_END_OF_STREAM)?;
        if self.is_end_of_stream() {
            return Err(bad_field("frame", self.seq, "flags", "end of stream, not a frame"));
        }
        check_seqs("frame", self.seq, self.prev_seq)?;
        let Some(format) = PixelFormat::from_code(self.pixel_format) else {
            return Err(ProtocolError::UnknownPixelFormat {
                seq: self.seq,
                code: self.pixel_format,
            });
        };
        let need = (self.width as usize)
            .checked_mul(self.height as usize)
            .and_then(|p| p.checked_mul(format.channels()));
        match need {
            Some(n) if n > 0 && n == payload_len && n <= max_bytes => Ok(format),
            _ => Err(ProtocolError::FrameSize {
                seq: self.seq,
                width: self.width,
                height: self.height,
                format: format.name(),
                payload: payload_len,
                max: max_bytes,
            }),
        }
    }
}

/// In front of every descriptor slice: the stamps of every stage the frame went through.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("dejavu::DescriptorHeader")]
pub struct DescriptorHeader {
    /// [`PROTOCOL_VERSION`] of the writer.
    pub version: u32,
    /// [`FLAG_END_OF_STREAM`] or 0.
    pub flags: u32,
    /// The frame's seq ([`FrameHeader::seq`]).
    pub seq: u64,
    /// The frame's timestamp ([`FrameHeader::stamp_ns`]).
    pub stamp_ns: u64,
    /// The model that made the descriptor.
    pub model: Name,
    /// The layer it was taken from.
    pub layer: Name,
    /// Number of `f32` in the payload.
    pub dim: u32,
    /// Index of this layer among the extractor's configured layers, and their count.
    pub layer_index: u16,
    /// See `layer_index`.
    pub layer_count: u16,
    // stage timings (ns), carried from the frame and added by the extractor
    /// [`FrameHeader::decode_ns`].
    pub decode_ns: u64,
    /// Duration of a frame `send()` in ingest (the previous frame's: see [`FrameHeader::prev_publish_ns`]).
    pub frame_publish_ns: u64,
    /// [`FrameHeader::sent_ns`].
    pub frame_sent_ns: u64,
    /// When the extractor became idle for this frame: done with its previous frame (or
    /// started) and about to take the next one from its queue. A frame sent before this stamp
    /// waited in the queue from `frame_sent_ns` to here (queue wait); transport runs from the
    /// later of the two to `frame_received_ns` (see `dejavu_telemetry::split_transport`).
    pub extractor_idle_ns: u64,
    /// When the extractor received the frame.
    pub frame_received_ns: u64,
    /// Time spent preprocessing the frame into the network's input.
    pub preprocess_ns: u64,
    /// Time spent in the network's forward pass.
    pub forward_ns: u64,
    /// Duration of the extractor's previous descriptor `send()` call.
    pub prev_publish_ns: u64,
    /// Stamped right before `send()`.
    pub sent_ns: u64,
    /// [`FrameHeader::prev_seq`].
    pub prev_seq: u64,
    /// [`FrameHeader::generation`].
    pub generation: u32,
    /// Zero; keeps the layout a multiple of 8 bytes.
    pub _reserved: u32,
}

impl DescriptorHeader {
    /// A descriptor header for `seq` of this protocol version, without predecessor ([`NO_SEQ`]).
    pub fn new(seq: u64) -> Self {
        Self { version: PROTOCOL_VERSION, seq, prev_seq: NO_SEQ, ..Default::default() }
    }
    /// Refuses another [`PROTOCOL_VERSION`].
    pub fn check_version(&self) -> Result<(), ProtocolError> {
        check("descriptor", self.seq, self.version)
    }
    /// Whether [`FLAG_END_OF_STREAM`] is set.
    pub fn is_end_of_stream(&self) -> bool {
        self.flags & FLAG_END_OF_STREAM != 0
    }
    /// Checks version, flags, seqs, the model and layer names, `layer_index` against
    /// `layer_count`, `dim` against the payload and `expected_dim`, and that every value is
    /// finite.
    pub fn validate(
        &self,
        payload: &[f32],
        expected_dim: Option<usize>,
    ) -> Result<(), ProtocolError> {
        self.check_version()?;
        let (what, seq) = ("descriptor", self.seq);
        check_flags(what, seq, self.flags, FLAG_END_OF_STREAM)?;
        if self.is_end_of_stream() {
            return Err(bad_field(what, seq, "flags", "end of stream, not a descriptor"));
        }
        check_seqs(what, seq, self.prev_seq)?;
        let layer = || self.layer.as_str().to_owned();
        if payload.len() != self.dim as usize {
            return Err(ProtocolError::DescriptorDim {
                seq: self.seq,
                layer: layer(),
                got: payload.len(),
                expected: self.dim as usize,
            });
        }
        if let Some(e) = expected_dim
            && e != payload.len()
        {
            return Err(ProtocolError::DescriptorDim {
                seq: self.seq,
                layer: layer(),
                got: payload.len(),
                expected: e,
            });
        }
        if let Some((index, &value)) = payload.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(ProtocolError::NotFinite { seq: self.seq, layer: layer(), index, value });
        }
        check_text(what, seq, "model", &self.model)?;
        check_text(what, seq, "layer", &self.layer)?;
        if self.layer_count == 0 || self.layer_index >= self.layer_count {
            return Err(bad_field(
                what,
                seq,
                "layer_index",
                format_args!("{} of {} layers", self.layer_index, self.layer_count),
            ));
        }
        Ok(())
    }
}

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
    /// [`PROTOCOL_VERSION`] of the writer.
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
    /// Refuses another [`PROTOCOL_VERSION`].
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

/// Flag bit of [`MapAck`]: the record is on disk (fsynced) under the configured flush policy.
pub const ACK_DURABLE: u32 = 2;
/// Flag bit of [`MapAck`]: the seq was already in the map (a replayed descriptor), nothing appended.
pub const ACK_DUPLICATE: u32 = 4;
/// Flag bit of [`MapAck`]: descriptor `seq` was refused, not stored: a frame between the map's
/// end (`last_seq`) and its predecessor (`prev_seq`) is missing. Ingest rewinds to
/// `last_seq + 1` (once per `generation`) and sends what followed again.
pub const ACK_GAP: u32 = 8;
/// Flag bit of [`MapAck`]: a mapper (re)started; its session ends at frame `last_seq`. `seq`
/// is that frame (0 for an empty session) and nothing was stored: the extractor forgets the
/// acks it waited for and ingest sends everything after `last_seq` again. (Acks count frames
/// in the source's traversal, from 0 in each map session; the map stores frame n of a session
/// as seq `first seq + n`.)
pub const ACK_RESET: u32 = 16;
/// Flag bit of [`MapAck`]: descriptor `seq` was received and loop-tested but not stored as a
/// place: it differs too little from the last stored place (not a keyframe,
/// docs/algorithms/keyframes.md). It is decided: `last_seq` counts it, and it is never stored
/// later in this map session (a restarted mapper, sent it again, decides it again the same way).
pub const ACK_NOT_STORED: u32 = 32;

/// Sent by the mapper after each descriptor is appended to the map (and after end of stream).
/// What an ack guarantees depends on the flush policy: see `docs/algorithms/pipeline.md`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("dejavu::MapAck")]
pub struct MapAck {
    /// [`PROTOCOL_VERSION`] of the writer.
    pub version: u32,
    /// [`FLAG_END_OF_STREAM`], [`ACK_DURABLE`], [`ACK_DUPLICATE`], [`ACK_NOT_STORED`],
    /// [`ACK_GAP`], [`ACK_RESET`].
    pub flags: u32,
    /// The seq answered.
    pub seq: u64,
    /// Records in the map after this insert.
    pub map_len: u64,
    /// The highest seq the mapper has decided in this map session ([`NO_SEQ`] when none): the
    /// map's last record, or a later frame acknowledged [`ACK_NOT_STORED`]. Everything the
    /// producer sent up to it is stored, was not a keyframe, or was skipped by the source. A
    /// reset states the map's last record (frames not stored after it are decided again).
    pub last_seq: u64,
    /// The generation of the descriptor answered ([`FrameHeader::generation`]; 0 for a reset).
    pub generation: u32,
    /// Zero; keeps the layout a multiple of 8 bytes.
    pub _reserved: u32,
}

impl MapAck {
    /// A gap refusal or a reset: no seq was stored by this message (never count it as stored).
    pub fn is_control(&self) -> bool {
        self.flags & (ACK_GAP | ACK_RESET) != 0
    }
    /// Refuses another [`PROTOCOL_VERSION`].
    pub fn check_version(&self) -> Result<(), ProtocolError> {
        check("ack", self.seq, self.version)
    }
    /// Whether [`FLAG_END_OF_STREAM`] is set.
    pub fn is_end_of_stream(&self) -> bool {
        self.flags & FLAG_END_OF_STREAM != 0
    }
    /// Checks version and flags: known bits only, a gap refusal and a reset not both.
    pub fn validate(&self) -> Result<(), ProtocolError> {
        self.check_version()?;
        let known =
            FLAG_END_OF_STREAM | ACK_DURABLE | ACK_DUPLICATE | ACK_GAP | ACK_RESET | ACK_NOT_STORED;
        check_flags("ack", self.seq, self.flags, known)?;
        if self.flags & ACK_GAP != 0 && self.flags & ACK_RESET != 0 {
            return Err(bad_field("ack", self.seq, "flags", "both a gap refusal and a reset"));
        }
        Ok(())
    }
}

/// What a query asks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QueryKind {
    /// Best `k` matches of the stored frame `seq` (among frames outside its exclusion window).
    BySeq,
    /// Best `k` matches of the descriptor in the request payload ("where am I?").
    ByDescriptor,
    /// Map statistics and per-stage latency summaries; no matches.
    Stats,
}

impl QueryKind {
    /// The code of this kind in [`QueryHeader::kind`].
    pub const fn code(self) -> u32 {
        match self {
            QueryKind::BySeq => 1,
            QueryKind::ByDescriptor => 2,
            QueryKind::Stats => 3,
        }
    }
    /// The kind of a code; `None` for an unknown one.
    pub const fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(QueryKind::BySeq),
            2 => Some(QueryKind::ByDescriptor),
            3 => Some(QueryKind::Stats),
            _ => None,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("dejavu::QueryHeader")]
/// The request header of a query (a request-response service): what is asked, of which frame.
pub struct QueryHeader {
    /// [`PROTOCOL_VERSION`] of the writer.
    pub version: u32,
    /// [`QueryKind::code`].
    pub kind: u32,
    /// The stored frame asked about ([`QueryKind::BySeq`]).
    pub seq: u64,
    /// How many matches to answer (1..=`mapper.k_max`; not for stats).
    pub k: u32,
    /// Length of the descriptor payload (ByDescriptor).
    pub dim: u32,
}

impl QueryHeader {
    /// A query of this protocol version.
    pub fn new(kind: QueryKind, seq: u64, k: u32, dim: u32) -> Self {
        Self { version: PROTOCOL_VERSION, kind: kind.code(), seq, k, dim }
    }
    /// Refuses another [`PROTOCOL_VERSION`].
    pub fn check_version(&self) -> Result<(), ProtocolError> {
        check("query", self.seq, self.version)
    }
    /// Checks version, kind, `k` (1..=`k_max`, except for stats) and, for a query by
    /// descriptor, `dim` against the payload's `payload_len` values. Returns the kind.
    pub fn validate(&self, payload_len: usize, k_max: u32) -> Result<QueryKind, ProtocolError> {
        self.check_version()?;
        let (what, seq) = ("query", self.seq);
        let Some(kind) = QueryKind::from_code(self.kind) else {
            return Err(bad_field(what, seq, "kind", format_args!("unknown code {}", self.kind)));
        };
        if kind == QueryKind::Stats {
            return Ok(kind);
        }
        if self.k == 0 || self.k > k_max {
            return Err(bad_field(
                what,
                seq,
                "k",
                format_args!("{} is not in 1..={k_max}", self.k),
            ));
        }
        if kind == QueryKind::ByDescriptor && (self.dim == 0 || self.dim as usize != payload_len) {
            return Err(bad_field(
                what,
                seq,
                "dim",
                format_args!("{} for a payload of {payload_len} values", self.dim),
            ));
        }
        Ok(kind)
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_str_round_trip_and_limits() {
        let s = Name::new("pool5").expect("fits");
        assert_eq!(s.as_str(), "pool5");
        assert!(matches!(
            FixedStr::<4>::new("conv3"),
            Err(ProtocolError::TextTooLong { len: 5, max: 4, .. })
        ));
        assert_eq!(FixedStr::<4>::truncated("héllo").as_str(), "hél");
        let bad = Name { len: 1000, ..Name::default() };
        assert_eq!(bad.as_str(), "<invalid>");
    }

    #[test]
    fn frame_validation() {
        let mut h = FrameHeader::new(7);
        h.width = 4;
        h.height = 2;
        h.pixel_format = PixelFormat::Rgb8.code();
        assert_eq!(h.validate(24, 100), Ok(PixelFormat::Rgb8));
        assert!(matches!(h.validate(23, 100), Err(ProtocolError::FrameSize { .. })));
        assert!(matches!(h.validate(24, 10), Err(ProtocolError::FrameSize { .. })));
        h.width = u32::MAX;
        h.height = u32::MAX;
        assert!(matches!(h.validate(24, 100), Err(ProtocolError::FrameSize { .. })));
        h.pixel_format = 9;
        assert_eq!(h.validate(24, 100), Err(ProtocolError::UnknownPixelFormat { seq: 7, code: 9 }));
        h.version = 99;
        assert!(matches!(h.validate(24, 100), Err(ProtocolError::VersionMismatch { got: 99, .. })));
    }

    #[test]
    fn descriptor_validation() {
        let h = DescriptorHeader {
            dim: 3,
            layer: Name::new("pool5").expect("fits"),
            layer_count: 1,
            ..DescriptorHeader::new(1)
        };
        assert_eq!(h.validate(&[0.0, 1.0, 0.0], Some(3)), Ok(()));
        assert!(matches!(
            h.validate(&[0.0, 1.0], Some(3)),
            Err(ProtocolError::DescriptorDim { .. })
        ));
        assert!(matches!(
            h.validate(&[0.0, 1.0, 0.0], Some(4)),
            Err(ProtocolError::DescriptorDim { expected: 4, .. })
        ));
        assert!(matches!(
            h.validate(&[0.0, f32::NAN, 0.0], None),
            Err(ProtocolError::NotFinite { index: 1, .. })
        ));
        // a version-1 sender (before extractor_idle_ns) is refused with both versions named
        let old = DescriptorHeader { version: 1, ..h };
        let e = old.validate(&[0.0, 1.0, 0.0], Some(3)).expect_err("old version");
        assert_eq!(
            e,
            ProtocolError::VersionMismatch {
                what: "descriptor",
                seq: 1,
                got: 1,
                expected: PROTOCOL_VERSION
            }
        );
        assert_eq!(
            e.to_string(),
            format!(
                "descriptor seq 1: protocol version 1, this build speaks version {PROTOCOL_VERSION}"
            )
        );
    }

    #[test]
    fn loop_closure_layout() {
        use core::mem::{align_of, offset_of, size_of};
        assert_eq!((size_of::<LoopClosure>(), align_of::<LoopClosure>()), (160, 8));
        let offsets = [
            (offset_of!(LoopClosure, version), 0),
            (offset_of!(LoopClosure, status), 4),
            (offset_of!(LoopClosure, query_seq), 8),
            (offset_of!(LoopClosure, match_seq), 16),
            (offset_of!(LoopClosure, distance), 24),
            (offset_of!(LoopClosure, score), 28),
            (offset_of!(LoopClosure, confidence), 32),
            (offset_of!(LoopClosure, log_expected_false), 40),
            (offset_of!(LoopClosure, velocity), 48),
            (offset_of!(LoopClosure, length), 52),
            (offset_of!(LoopClosure, z), 56),
            (offset_of!(LoopClosure, support_z), 60),
            (offset_of!(LoopClosure, matcher), 64),
            (offset_of!(LoopClosure, query_stamp_ns), 72),
            (offset_of!(LoopClosure, match_stamp_ns), 80),
            (offset_of!(LoopClosure, frame_sent_ns), 88),
            (offset_of!(LoopClosure, sent_ns), 96),
            (offset_of!(LoopClosure, layer), 104),
        ];
        for (i, (got, want)) in offsets.into_iter().enumerate() {
            assert_eq!(got, want, "field {i}");
        }
        assert_eq!(size_of::<Name>(), 52, "the layer name ends at 156, then 4 bytes of padding");
    }

    #[test]
    fn decision_codes_and_names() {
        let names: Vec<&str> = decision::ALL.iter().map(|&c| decision::name(c)).collect();
        assert_eq!(
            names,
            [
                "accepted",
                "low_confidence",
                "no_sequence_support",
                "too_few_candidates",
                "inside_exclusion_window",
                "above_threshold"
            ]
        );
        assert_eq!(decision::name(99), "unknown");
        let c = LoopClosure {
            status: decision::LOW_CONFIDENCE,
            match_seq: NO_SEQ,
            ..Default::default()
        };
        assert!(!c.is_accepted() && c.matched().is_none());
        assert_eq!(c.status_name(), "low_confidence");
        assert_eq!(
            (matcher::name(matcher::SEQUENCE), matcher::name(matcher::SINGLE)),
            ("sequence", "single")
        );
    }

    #[test]
    fn fixed_str_says_why_it_holds_no_text() {
        let long = Name { len: 49, ..Name::default() };
        assert_eq!(long.try_as_str(), Err(TextError::TooLong { len: 49, max: 48 }));
        let mut bytes = [0u8; 48];
        bytes[..3].copy_from_slice(&[b'a', 0xff, b'b']);
        let not_utf8 = Name { len: 3, bytes };
        assert_eq!(not_utf8.try_as_str(), Err(TextError::NotUtf8 { valid_up_to: 1 }));
        assert_eq!(not_utf8.as_str(), "<invalid>");
        assert_eq!(Name { len: 48, bytes: [b'x'; 48] }.try_as_str().map(str::len), Ok(48));
        assert_eq!(Name { len: u32::MAX, ..Name::default() }.as_str(), "<invalid>");
    }

    fn field_of(e: Result<impl fmt::Debug, ProtocolError>) -> &'static str {
        match e {
            Err(ProtocolError::BadField { field, .. }) => field,
            other => panic!("not a bad field: {other:?}"),
        }
    }

    fn good_frame() -> FrameHeader {
        FrameHeader {
            width: 2,
            height: 2,
            pixel_format: PixelFormat::Gray8.code(),
            ..FrameHeader::new(5)
        }
    }

    #[test]
    fn frame_flags_and_seqs_are_checked() {
        assert_eq!(good_frame().validate(4, 100), Ok(PixelFormat::Gray8));
        assert_eq!(field_of(FrameHeader { flags: 0x40, ..good_frame() }.validate(4, 100)), "flags");
        assert_eq!(field_of(FrameHeader::end_of_stream(5).validate(0, 100)), "flags");
        assert_eq!(
            field_of(FrameHeader { prev_seq: 5, ..good_frame() }.validate(4, 100)),
            "prev_seq"
        );
        assert_eq!(
            FrameHeader { prev_seq: 4, ..good_frame() }.validate(4, 100),
            Ok(PixelFormat::Gray8)
        );
        assert_eq!(field_of(FrameHeader { seq: NO_SEQ, ..good_frame() }.validate(4, 100)), "seq");
        let e = FrameHeader { flags: 0x42, ..good_frame() }.validate(4, 100).expect_err("flags");
        assert_eq!(e.to_string(), "frame seq 5: flags: unknown bits 0x42 (known 0x1)");
        // the end of stream
        let eos = FrameHeader { prev_seq: 3, ..FrameHeader::end_of_stream(4) };
        assert_eq!(eos.validate_end_of_stream(0), Ok(()));
        assert_eq!(field_of(eos.validate_end_of_stream(1)), "payload");
        assert_eq!(field_of(good_frame().validate_end_of_stream(0)), "flags");
        assert_eq!(
            field_of(FrameHeader { prev_seq: 9, ..eos }.validate_end_of_stream(0)),
            "prev_seq"
        );
    }

    fn good_descriptor() -> DescriptorHeader {
        DescriptorHeader {
            dim: 2,
            model: Name::new("squeezenet").expect("fits"),
            layer: Name::new("pool5").expect("fits"),
            layer_index: 1,
            layer_count: 2,
            prev_seq: 0,
            ..DescriptorHeader::new(1)
        }
    }

    #[test]
    fn descriptor_indices_names_and_flags_are_checked() {
        let d = [0.5f32, 0.5];
        assert_eq!(good_descriptor().validate(&d, Some(2)), Ok(()));
        let bad = |h: DescriptorHeader| field_of(h.validate(&d, Some(2)));
        assert_eq!(bad(DescriptorHeader { layer_index: 2, ..good_descriptor() }), "layer_index");
        assert_eq!(
            bad(DescriptorHeader { layer_count: 0, layer_index: 0, ..good_descriptor() }),
            "layer_index"
        );
        assert_eq!(bad(DescriptorHeader { flags: 2, ..good_descriptor() }), "flags");
        assert_eq!(
            bad(DescriptorHeader { flags: FLAG_END_OF_STREAM, ..good_descriptor() }),
            "flags"
        );
        assert_eq!(bad(DescriptorHeader { prev_seq: 1, ..good_descriptor() }), "prev_seq");
        let mut model = good_descriptor();
        model.model = Name { len: 100, ..Name::default() };
        assert_eq!(bad(model), "model");
        let mut layer = good_descriptor();
        layer.layer = Name { len: 1, bytes: [0x80; 48] };
        let e = layer.validate(&d, Some(2)).expect_err("not UTF-8");
        assert_eq!(e.to_string(), "descriptor seq 1: layer: not UTF-8 (valid up to byte 0)");
        // a wrong size is refused as such before the names and indices
        let both = DescriptorHeader { layer_index: 9, ..good_descriptor() };
        assert!(matches!(both.validate(&[0.5], Some(2)), Err(ProtocolError::DescriptorDim { .. })));
    }

    #[test]
    fn acks_closures_queries_and_responses_are_checked() {
        let ack = MapAck {
            version: PROTOCOL_VERSION,
            flags: ACK_DURABLE | ACK_DUPLICATE,
            ..Default::default()
        };
        assert_eq!(ack.validate(), Ok(()));
        assert_eq!(field_of(MapAck { flags: 64, ..ack }.validate()), "flags");
        assert_eq!(field_of(MapAck { flags: ACK_GAP | ACK_RESET, ..ack }.validate()), "flags");
        assert!(matches!(
            MapAck { version: 3, ..ack }.validate(),
            Err(ProtocolError::VersionMismatch { .. })
        ));

        let c = LoopClosure {
            version: PROTOCOL_VERSION,
            matcher: matcher::SINGLE,
            ..Default::default()
        };
        assert_eq!(c.validate(), Ok(()));
        assert_eq!(field_of(LoopClosure { status: 6, ..c }.validate()), "status");
        assert_eq!(field_of(LoopClosure { matcher: 0, ..c }.validate()), "matcher");
        assert_eq!(
            field_of(LoopClosure { layer: Name { len: 60, ..Name::default() }, ..c }.validate()),
            "layer"
        );

        let q = QueryHeader::new(QueryKind::ByDescriptor, 0, 5, 3);
        assert_eq!(q.validate(3, 64), Ok(QueryKind::ByDescriptor));
        assert_eq!(field_of(q.validate(4, 64)), "dim");
        assert_eq!(field_of(QueryHeader { k: 0, ..q }.validate(3, 64)), "k");
        assert_eq!(field_of(QueryHeader { k: u32::MAX, ..q }.validate(3, 64)), "k");
        assert_eq!(field_of(QueryHeader { kind: 0, ..q }.validate(3, 64)), "kind");
        let stats = QueryHeader::new(QueryKind::Stats, 0, 0, 0);
        assert_eq!(stats.validate(0, 64), Ok(QueryKind::Stats));
        assert_eq!(
            QueryHeader::new(QueryKind::BySeq, 7, 64, 0).validate(0, 64),
            Ok(QueryKind::BySeq)
        );

        let mut r = ResponseHeader::ok();
        r.stage_count = 1;
        r.stages[0].stage = dejavu_telemetry::Stage::Decode as u32;
        assert_eq!(r.validate(), Ok(()));
        assert_eq!(r.try_stages().map(<[StageStat]>::len), Ok(1));
        let over = ResponseHeader { stage_count: MAX_STAGES as u32 + 1, ..r };
        assert_eq!(field_of(over.try_stages()), "stage_count");
        assert_eq!(over.stages().len(), MAX_STAGES, "the safe accessor reads the whole array");
        assert_eq!(field_of(over.validate()), "stage_count");
        let mut unknown = r;
        unknown.stages[0].stage = 999;
        assert_eq!(field_of(unknown.validate()), "stages");
        assert_eq!(field_of(ResponseHeader { status: 77, ..r }.validate()), "status");
        let mut msg = r;
        msg.message = Text { len: 201, ..Text::default() };
        assert_eq!(field_of(msg.validate()), "message");
        let mut model = r;
        model.stats.model = Name { len: 1, bytes: [0xc3; 48] };
        assert_eq!(field_of(model.validate()), "stats.model");
    }
}
