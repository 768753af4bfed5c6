//! The checks every header's `validate` makes: version, flag bits, texts, seqs.

use core::fmt;

use super::*;
use crate::{PROTOCOL_VERSION, ProtocolError};

pub(super) fn check(what: &'static str, seq: u64, got: u32) -> Result<(), ProtocolError> {
    if got == PROTOCOL_VERSION {
        Ok(())
    } else {
        Err(ProtocolError::VersionMismatch { what, seq, got, expected: PROTOCOL_VERSION })
    }
}

pub(super) fn bad_field(
    what: &'static str,
    seq: u64,
    field: &'static str,
    problem: impl fmt::Display,
) -> ProtocolError {
    ProtocolError::BadField { what, seq, field, problem: problem.to_string() }
}

/// Refuses flag bits outside `known`.
pub(super) fn check_flags(
    what: &'static str,
    seq: u64,
    flags: u32,
    known: u32,
) -> Result<(), ProtocolError> {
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
pub(super) fn check_text<'a, const N: usize>(
    what: &'static str,
    seq: u64,
    field: &'static str,
    text: &'a FixedStr<N>,
) -> Result<&'a str, ProtocolError> {
    text.try_as_str().map_err(|e| bad_field(what, seq, field, e))
}

/// A frame's seq and predecessor: `seq` is not [`NO_SEQ`], and `prev_seq` is [`NO_SEQ`] or
/// lower than `seq` (the traversal goes forward).
pub(super) fn check_seqs(what: &'static str, seq: u64, prev_seq: u64) -> Result<(), ProtocolError> {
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
