//! Frames: the pixel layouts, and the header in front of every frame's pixels.

use iceoryx2::prelude::ZeroCopySend;

use super::*;
use crate::{PROTOCOL_VERSION, ProtocolError};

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
