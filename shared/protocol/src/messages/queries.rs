//! Queries: what a client asks the mapper.

use iceoryx2::prelude::ZeroCopySend;

use super::*;
use crate::{PROTOCOL_VERSION, ProtocolError};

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
