//! Fixed-capacity UTF-8 strings that live in shared memory (names, error texts).

use core::fmt;

use iceoryx2::prelude::ZeroCopySend;

use crate::ProtocolError;

/// A fixed-capacity UTF-8 string that can live in shared memory.
#[repr(C)]
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct FixedStr<const N: usize> {
    pub(super) len: u32,
    pub(super) bytes: [u8; N],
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
