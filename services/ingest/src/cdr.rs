//! A checked reader of OMG CDR (XCDR1, the encoding of ROS 2 messages in bags): the 4-byte
//! encapsulation header, then primitives aligned to their size from the end of that header,
//! strings as `u32` length (with the terminating NUL) + bytes, sequences as `u32` count +
//! elements. Every read is bounds-checked; strings are limited to [`MAX_STRING`] bytes.

/// Longest string accepted (frame ids, encodings, formats are short).
pub const MAX_STRING: usize = 4096;

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum CdrError {
    #[error("message of {len} bytes ends inside `{field}` (needs {need} bytes at offset {at})")]
    Truncated { field: &'static str, at: usize, need: usize, len: usize },
    #[error("unknown CDR encapsulation {0:#06x} (known: 0x0000 CDR_BE, 0x0001 CDR_LE)")]
    Encapsulation(u16),
    #[error("`{field}`: string of {len} bytes, longer than {MAX_STRING}")]
    StringTooLong { field: &'static str, len: usize },
    #[error("`{field}`: string is not NUL-terminated UTF-8")]
    BadString { field: &'static str },
}

/// A cursor over one CDR-encoded message.
pub struct CdrReader<'a> {
    buf: &'a [u8],
    /// Offset in `buf`; alignment counts from [`ORIGIN`].
    pos: usize,
    little: bool,
}

/// Alignment origin: the end of the encapsulation header.
const ORIGIN: usize = 4;

impl<'a> CdrReader<'a> {
    /// Reads the encapsulation header.
    pub fn new(buf: &'a [u8]) -> Result<Self, CdrError> {
        let Some(h) = buf.get(..ORIGIN) else {
            return Err(CdrError::Truncated {
                field: "encapsulation",
                at: 0,
                need: 4,
                len: buf.len(),
            });
        };
        let kind = u16::from_be_bytes([h[0], h[1]]);
        let little = match kind {
            0x0000 => false,
            0x0001 => true,
            k => return Err(CdrError::Encapsulation(k)),
        };
        Ok(Self { buf, pos: ORIGIN, little })
    }

    fn take(&mut self, field: &'static str, align: usize, n: usize) -> Result<&'a [u8], CdrError> {
        let rel = self.pos - ORIGIN;
        let at = self.pos + (align - rel % align) % align;
        let end = at.checked_add(n);
        match end.and_then(|e| self.buf.get(at..e)) {
            Some(b) => {
                self.pos = at + n;
                Ok(b)
            }
            None => Err(CdrError::Truncated { field, at, need: n, len: self.buf.len() }),
        }
    }

    pub fn u8(&mut self, field: &'static str) -> Result<u8, CdrError> {
        Ok(self.take(field, 1, 1)?[0])
    }

    pub fn u32(&mut self, field: &'static str) -> Result<u32, CdrError> {
        let b = self.take(field, 4, 4)?;
        let a = [b[0], b[1], b[2], b[3]];
        Ok(if self.little { u32::from_le_bytes(a) } else { u32::from_be_bytes(a) })
    }

    pub fn i32(&mut self, field: &'static str) -> Result<i32, CdrError> {
        Ok(self.u32(field)? as i32)
    }

    /// A string (its NUL removed), at most [`MAX_STRING`] bytes.
    pub fn string(&mut self, field: &'static str) -> Result<&'a str, CdrError> {
        let len = self.u32(field)? as usize;
        if len > MAX_STRING {
            return Err(CdrError::StringTooLong { field, len });
        }
        if len == 0 {
            return Ok("");
        }
        let b = self.take(field, 1, len)?;
        match b.split_last() {
            Some((0, text)) => std::str::from_utf8(text).map_err(|_| CdrError::BadString { field }),
            _ => Err(CdrError::BadString { field }),
        }
    }

    /// A `uint8[]` sequence, borrowed from the message.
    pub fn bytes(&mut self, field: &'static str) -> Result<&'a [u8], CdrError> {
        let n = self.u32(field)? as usize;
        self.take(field, 1, n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aligned_fields_in_both_byte_orders() {
        // LE: u8 7, pad to 4, u32 0x01020304, string "ab", sequence [9, 8]
        let le =
            [0, 1, 0, 0, 7, 0, 0, 0, 4, 3, 2, 1, 3, 0, 0, 0, b'a', b'b', 0, 0, 2, 0, 0, 0, 9, 8];
        let mut r = CdrReader::new(&le).expect("header");
        assert_eq!(r.u8("a"), Ok(7));
        assert_eq!(r.u32("b"), Ok(0x0102_0304));
        assert_eq!(r.string("c"), Ok("ab"));
        assert_eq!(r.bytes("d"), Ok(&[9u8, 8][..]));
        let be = [0, 0, 0, 0, 0, 0, 0, 5];
        assert_eq!(CdrReader::new(&be).and_then(|mut r| r.u32("x")), Ok(5));
    }

    #[test]
    fn bad_input_is_an_error_naming_the_field() {
        assert!(matches!(CdrReader::new(&[0, 1]), Err(CdrError::Truncated { .. })));
        assert_eq!(CdrReader::new(&[0, 9, 0, 0]).err(), Some(CdrError::Encapsulation(9)));
        // sequence claims 1000 bytes, has 2
        let short = [0, 1, 0, 0, 0xe8, 3, 0, 0, 1, 2];
        let e = CdrReader::new(&short).and_then(|mut r| r.bytes("data").map(<[u8]>::len));
        assert!(matches!(e, Err(CdrError::Truncated { field: "data", need: 1000, .. })), "{e:?}");
        let huge = [0, 1, 0, 0, 0xff, 0xff, 0xff, 0xff];
        let e = CdrReader::new(&huge).and_then(|mut r| r.string("encoding").map(str::len));
        assert!(matches!(e, Err(CdrError::StringTooLong { field: "encoding", .. })), "{e:?}");
        let no_nul = [0, 1, 0, 0, 2, 0, 0, 0, b'a', b'b'];
        let e = CdrReader::new(&no_nul).and_then(|mut r| r.string("format").map(str::len));
        assert_eq!(e, Err(CdrError::BadString { field: "format" }));
    }
}
