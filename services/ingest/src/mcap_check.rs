//! A bag record's length-prefixed fields checked against the record's bytes before the `mcap`
//! crate parses it. The crate (0.26, through binrw) reserves a string's declared length, a
//! `u32` of the file (up to 4 GiB), before it finds that the record is shorter; a record whose
//! string or map runs past its end is refused here instead, so no allocation is sized by a
//! length the record does not back. Fields without a string (messages, indexes of integers)
//! are read element by element by the crate and need no check.

use mcap::records::op;

/// A record refused: which record type, which field, what it declares and what is left.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{record} record: {field} declares {declared} bytes, {left} left in the record")]
pub struct RecordError {
    /// The record type (`channel`, `schema`, ...).
    pub record: &'static str,
    /// The field whose length runs past the record.
    pub field: &'static str,
    /// The length the field declares (or a fixed field's size).
    pub declared: u64,
    /// The record's bytes left where the field starts.
    pub left: u64,
}

/// The record type's name for opcode `op` (`"opcode 0x42"`-style names are not needed: records
/// the check does not know pass unchecked).
pub fn record_name(opcode: u8) -> &'static str {
    match opcode {
        op::HEADER => "header",
        op::FOOTER => "footer",
        op::SCHEMA => "schema",
        op::CHANNEL => "channel",
        op::MESSAGE => "message",
        op::CHUNK => "chunk",
        op::MESSAGE_INDEX => "message index",
        op::CHUNK_INDEX => "chunk index",
        op::ATTACHMENT => "attachment",
        op::ATTACHMENT_INDEX => "attachment index",
        op::STATISTICS => "statistics",
        op::METADATA => "metadata",
        op::METADATA_INDEX => "metadata index",
        op::SUMMARY_OFFSET => "summary offset",
        op::DATA_END => "data end",
        _ => "unknown",
    }
}

/// Walks a record body field by field.
struct Fields<'a> {
    body: &'a [u8],
    pos: usize,
    record: &'static str,
}

impl Fields<'_> {
    fn left(&self) -> usize {
        self.body.len().saturating_sub(self.pos)
    }

    fn refuse(&self, field: &'static str, declared: u64) -> RecordError {
        RecordError { record: self.record, field, declared, left: self.left() as u64 }
    }

    /// Skips `n` bytes of fixed-size fields.
    fn skip(&mut self, n: usize, field: &'static str) -> Result<(), RecordError> {
        if n > self.left() {
            return Err(self.refuse(field, n as u64));
        }
        self.pos += n;
        Ok(())
    }

    fn u32(&mut self, field: &'static str) -> Result<u32, RecordError> {
        let Some(b) = self.body.get(self.pos..self.pos + 4) else {
            return Err(self.refuse(field, 4));
        };
        self.pos += 4;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    /// A `u32` length and that many bytes.
    fn string(&mut self, field: &'static str) -> Result<(), RecordError> {
        let len = self.u32(field)?;
        self.skip(len as usize, field).map_err(|_| self.refuse(field, u64::from(len)))
    }

    /// A map of strings to strings: its `u32` byte length, then key and value strings while
    /// the map's bytes last (as the crate reads it).
    fn string_map(&mut self, field: &'static str) -> Result<(), RecordError> {
        let len = self.u32(field)? as usize;
        if len > self.left() {
            return Err(self.refuse(field, len as u64));
        }
        let start = self.pos;
        while self.pos - start < len {
            self.string(field)?;
            self.string(field)?;
        }
        Ok(())
    }

    /// A map of fixed-size `pair`s: its `u32` byte length, then whole pairs while the map's
    /// bytes last (as the crate reads it).
    fn int_map(&mut self, pair: usize, field: &'static str) -> Result<(), RecordError> {
        let len = self.u32(field)? as usize;
        self.skip(len.div_ceil(pair) * pair, field)
    }
}

/// Checks that every string and string map of record `opcode` lies within `body`.
pub fn check(opcode: u8, body: &[u8]) -> Result<(), RecordError> {
    let mut f = Fields { body, pos: 0, record: record_name(opcode) };
    match opcode {
        op::HEADER => {
            f.string("profile")?;
            f.string("library")
        }
        op::SCHEMA => {
            f.skip(2, "id")?;
            f.string("name")?;
            f.string("encoding")
        }
        op::CHANNEL => {
            f.skip(4, "id, schema id")?;
            f.string("topic")?;
            f.string("message encoding")?;
            f.string_map("metadata")
        }
        op::CHUNK => {
            f.skip(28, "times, uncompressed size and CRC")?;
            f.string("compression")
        }
        op::CHUNK_INDEX => {
            f.skip(32, "times, chunk offset and length")?;
            f.int_map(10, "message index offsets")?;
            f.skip(8, "message index length")?;
            f.string("compression")
        }
        op::ATTACHMENT => {
            f.skip(16, "times")?;
            f.string("name")?;
            f.string("media type")
        }
        op::ATTACHMENT_INDEX => {
            f.skip(40, "offset, length, times and size")?;
            f.string("name")?;
            f.string("media type")
        }
        op::METADATA => {
            f.string("name")?;
            f.string_map("metadata")
        }
        op::METADATA_INDEX => {
            f.skip(16, "offset and length")?;
            f.string("name")
        }
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn string(s: &str) -> Vec<u8> {
        let mut v = (s.len() as u32).to_le_bytes().to_vec();
        v.extend_from_slice(s.as_bytes());
        v
    }

    fn channel(topic_len: Option<u32>) -> Vec<u8> {
        let mut b = vec![1, 0, 1, 0];
        match topic_len {
            Some(n) => b.extend_from_slice(&n.to_le_bytes()),
            None => b.extend_from_slice(&string("/camera")),
        }
        b.extend_from_slice(&string("cdr"));
        let mut map = string("k");
        map.extend_from_slice(&string("v"));
        b.extend_from_slice(&(map.len() as u32).to_le_bytes());
        b.extend_from_slice(&map);
        b
    }

    #[test]
    fn a_well_formed_record_passes_and_the_crate_parses_it() {
        let body = channel(None);
        assert_eq!(check(op::CHANNEL, &body), Ok(()));
        assert!(mcap::parse_record(op::CHANNEL, &body).is_ok());
    }

    #[test]
    fn a_string_longer_than_its_record_is_refused_naming_record_and_field() {
        let body = channel(Some(u32::MAX));
        let e = check(op::CHANNEL, &body).expect_err("refused");
        assert_eq!((e.record, e.field, e.declared), ("channel", "topic", u64::from(u32::MAX)));
        assert!(e.to_string().contains("channel record: topic declares 4294967295 bytes"), "{e}");
        // a map, a schema name, a metadata value: each checked
        let mut map = channel(None);
        let n = map.len();
        map[n - 4..].copy_from_slice(&u32::MAX.to_le_bytes());
        assert_eq!(check(op::CHANNEL, &map).map_err(|e| e.field), Err("metadata"));
        let schema = [&[1u8, 0][..], &string("sensor_msgs/msg/Image"), &[0xff; 4]].concat();
        assert_eq!(check(op::SCHEMA, &schema).map_err(|e| e.field), Err("encoding"));
        let meta = [&string("m")[..], &12u32.to_le_bytes(), &string("k"), &[200, 0, 0, 0]].concat();
        assert_eq!(check(op::METADATA, &meta).map_err(|e| e.field), Err("metadata"));
        assert_eq!(check(op::HEADER, &[]).map_err(|e| e.field), Err("profile"));
    }
}
