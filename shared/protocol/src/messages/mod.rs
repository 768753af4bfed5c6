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
//! with a [`ProtocolError`](crate::ProtocolError) naming the message, its seq and the field, another version, unknown
//! flag bits, a size the payload does not match, an index past its count, a text that is not
//! UTF-8 or longer than its field, a count past its array, an unknown code. No accessor panics
//! or reads out of bounds on any bit pattern ([`FixedStr::as_str`], [`ResponseHeader::stages`]
//! fall back to a safe value; their `try_` twins say what is wrong).

mod acks;
mod checks;
mod closures;
mod descriptors;
mod frames;
mod queries;
mod responses;
#[cfg(test)]
mod tests;
mod text;

pub use acks::*;
use checks::*;
pub use closures::*;
pub use descriptors::*;
pub use frames::*;
pub use queries::*;
pub use responses::*;
pub use text::*;
