//! The mapper's acknowledgements of stored descriptors, and their flag bits.

use iceoryx2::prelude::ZeroCopySend;

use super::*;
use crate::ProtocolError;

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
    /// [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION) of the writer.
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
    /// Refuses another [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION).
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
