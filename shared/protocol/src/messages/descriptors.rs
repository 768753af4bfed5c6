//! Descriptors: the header in front of every descriptor, with the stamps of each stage.

use iceoryx2::prelude::ZeroCopySend;

use super::*;
use crate::{PROTOCOL_VERSION, ProtocolError};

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
