//! The in-memory map: descriptor records in insertion order, stored contiguously, with an 8-bit
//! copy of every descriptor that the map's exact queries screen before re-scoring exactly
//! (`crate::screen`), or an approximate index whose candidates are re-ranked exactly
//! (`crate::ann`, `crate::approx`).

use crate::IndexError;
use crate::ann::{ANN_BATCH, Ann, AnnError, IndexOptions};
use crate::format::{F16_MAX, Precision};
use crate::link::Link;
use crate::screen::{Codes, Query, knn_screened};
use crate::search::{MatRef, squared_norms};
use crate::session::{Session, SessionNameError, validate_session_name};

/// What a map holds: descriptors of one layer of one model, each `dim` values long.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MapSpec {
    /// Model name (e.g. `squeezenet1_1`).
    pub model: String,
    /// Layer (tap) name (e.g. `pool5`).
    pub layer: String,
    /// Descriptor length.
    pub dim: usize,
}

/// A stored record, borrowed from the map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordRef<'a> {
    /// Frame sequence number (strictly increasing along the map).
    pub seq: u64,
    /// Capture time stamp, nanoseconds (the producer's clock; not interpreted here).
    pub timestamp_ns: u64,
    /// The descriptor.
    pub descriptor: &'a [f32],
    /// The id of its map session ([`Map::sessions`]; 0 in a map that has none).
    pub session: u32,
}

/// One match found in the map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// Sequence number of the matched record.
    pub seq: u64,
    /// Its time stamp.
    pub timestamp_ns: u64,
    /// Euclidean distance to the query descriptor.
    pub distance: f32,
}

/// Errors of map operations. Each carries the values that made the operation fail.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MapError {
    /// The descriptor's length is not the map's dim.
    #[error(
        "descriptor for seq {seq} has {got} values but map {model}/{layer} holds {expected}-d descriptors"
    )]
    WrongDim {
        /// The record's seq.
        seq: u64,
        /// Values given.
        got: usize,
        /// The map's dim.
        expected: usize,
        /// The map's model.
        model: String,
        /// The map's layer.
        layer: String,
    },
    /// The descriptor holds NaN or an infinity.
    #[error("descriptor for seq {seq} has non-finite value {value} at position {position}")]
    NonFinite {
        /// The record's seq.
        seq: u64,
        /// Index of the value in the descriptor.
        position: usize,
        /// The value.
        value: f32,
    },
    /// A record with this seq is already in the map.
    #[error("seq {seq} is already in the map (map holds {len} records, seqs {first}..={last})")]
    DuplicateSeq {
        /// The seq inserted again.
        seq: u64,
        /// Records in the map.
        len: usize,
        /// The map's first seq.
        first: u64,
        /// The map's last seq.
        last: u64,
    },
    /// Seqs must increase along the map.
    #[error("seq {seq} arrives after seq {last}: seqs must increase along the map")]
    OutOfOrder {
        /// The seq inserted.
        seq: u64,
        /// The map's last seq, which it does not exceed.
        last: u64,
    },
    /// No record with this seq.
    #[error("seq {seq} is not in the map ({len} records{range})", range = range_text(*first_last))]
    UnknownSeq {
        /// The seq asked for.
        seq: u64,
        /// Records in the map.
        len: usize,
        /// The map's first and last seq, when it has any.
        first_last: Option<(u64, u64)>,
    },
    /// The map's dim is 0.
    #[error("map {model}/{layer}: dim must be at least 1")]
    ZeroDim {
        /// The map's model.
        model: String,
        /// The map's layer.
        layer: String,
    },
    /// A query descriptor is malformed (wrong dim, NaN).
    #[error("query descriptor: {0}")]
    Query(#[from] IndexError),
    /// A value does not fit the map's f16 codes.
    #[error(
        "descriptor for seq {seq} has value {value} at position {position}, beyond the f16 codes' range (±{F16_MAX})"
    )]
    OutOfRange {
        /// The record's seq.
        seq: u64,
        /// Index of the value in the descriptor.
        position: usize,
        /// The value.
        value: f32,
    },
    /// The approximate index failed.
    #[error(transparent)]
    Ann(#[from] AnnError),
    /// A map session name that cannot be used.
    #[error(transparent)]
    SessionName(#[from] SessionNameError),
    /// A map session of this name is already in the map.
    #[error(
        "map session '{name}' is already in the map (map session {id}); map session names are unique"
    )]
    DuplicateSession {
        /// The name.
        name: String,
        /// The id of the map session that has it.
        id: u32,
    },
    /// A map session that cannot be appended to the map's session table (its id or its first
    /// seq).
    #[error("map session {id} '{name}': {reason}")]
    BadSession {
        /// Its id.
        id: u32,
        /// Its name.
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// A link that cannot join the map (a place not stored, not older, out of order, twice).
    #[error("{link}: {reason}")]
    BadLink {
        /// The link.
        link: Link,
        /// What is wrong.
        reason: String,
    },
    /// A record of another map session than the one appends go to, the one of the highest id
    /// in the map's session table (a map session's records are contiguous).
    #[error(
        "seq {seq} belongs to map session {session}, but records are appended to map session {current}, the highest id of the map's session table"
    )]
    WrongSession {
        /// The record's seq.
        seq: u64,
        /// Its map session's id.
        session: u32,
        /// The id of the map session appends go to, the highest of the table (`u32::MAX`:
        /// none).
        current: u32,
    },
}

fn range_text(first_last: Option<(u64, u64)>) -> String {
    match first_last {
        Some((a, b)) => format!(", seqs {a}..={b}"),
        None => String::new(),
    }
}

/// The map: records `(seq, timestamp_ns, descriptor)` in insertion order, seqs strictly
/// increasing, descriptors finite and `spec.dim` long (checked once, on append).
#[derive(Debug)]
pub struct Map {
    spec: MapSpec,
    precision: Precision,
    seqs: Vec<u64>,
    stamps: Vec<u64>,
    data: Vec<f32>,
    norms: Vec<f32>,
    /// The map session id of each record.
    rec_sessions: Vec<u32>,
    /// The map's session table, by id.
    sessions: Vec<Session>,
    /// The links between places, in increasing order of (seq, to).
    links: Vec<Link>,
    /// The insertion index of each map session's first record (= the number of records before
    /// it).
    session_starts: Vec<usize>,
    /// The 8-bit screen of the exact search; empty (and not kept) while `ann` answers.
    codes: Codes,
    pub(crate) index: IndexOptions,
    pub(crate) ann: Option<Ann>,
    /// While a file is loaded: appends keep no search structure (built once at the end).
    pub(crate) deferred: bool,
}

impl Clone for Map {
    fn clone(&self) -> Self {
        let mut m = Self {
            spec: self.spec.clone(),
            precision: self.precision,
            seqs: self.seqs.clone(),
            stamps: self.stamps.clone(),
            data: self.data.clone(),
            norms: self.norms.clone(),
            rec_sessions: self.rec_sessions.clone(),
            sessions: self.sessions.clone(),
            links: self.links.clone(),
            session_starts: self.session_starts.clone(),
            codes: self.codes.clone(),
            index: self.index,
            ann: self.ann.as_ref().and_then(|a| a.duplicate(self.spec.dim).ok()),
            deferred: self.deferred,
        };
        if self.ann.is_some() && m.ann.is_none() {
            // the copy could not be made natively: rebuild it (or search exactly)
            m.ann = Ann::build(m.descriptors(), self.index.params).ok();
            if m.ann.is_none() {
                m.rebuild_screen();
            }
        }
        m
    }
}

impl Map {
    /// An empty map of f32 values, searched exactly.
    pub fn new(spec: MapSpec) -> Result<Self, MapError> {
        Self::with_precision(spec, Precision::F32)
    }

    /// An empty map whose values are stored at `precision` (rounded on append), searched
    /// exactly.
    pub fn with_precision(spec: MapSpec, precision: Precision) -> Result<Self, MapError> {
        if spec.dim == 0 {
            return Err(MapError::ZeroDim { model: spec.model, layer: spec.layer });
        }
        Ok(Self {
            spec,
            precision,
            seqs: Vec::new(),
            stamps: Vec::new(),
            data: Vec::new(),
            norms: Vec::new(),
            rec_sessions: Vec::new(),
            sessions: Vec::new(),
            links: Vec::new(),
            session_starts: Vec::new(),
            codes: Codes::default(),
            index: IndexOptions { kind: crate::IndexKind::Exact, ..IndexOptions::default() },
            ann: None,
            deferred: false,
        })
    }

    /// The precision of the stored values.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// What the map holds.
    pub fn spec(&self) -> &MapSpec {
        &self.spec
    }
    /// Descriptor length.
    pub fn dim(&self) -> usize {
        self.spec.dim
    }
    /// Number of records.
    pub fn len(&self) -> usize {
        self.seqs.len()
    }
    /// True when the map holds no record.
    pub fn is_empty(&self) -> bool {
        self.seqs.is_empty()
    }
    /// Seq of the first and last records.
    pub fn seq_range(&self) -> Option<(u64, u64)> {
        Some((*self.seqs.first()?, *self.seqs.last()?))
    }
    /// Bytes of descriptor storage in use (the f32 descriptors; see also [`Map::screen_bytes`]).
    pub fn descriptor_bytes(&self) -> usize {
        self.data.len() * std::mem::size_of::<f32>()
    }
    /// Bytes of the 8-bit search copy (a quarter of [`Map::descriptor_bytes`], plus 24 bytes a
    /// record); 0 while the approximate index answers.
    pub fn screen_bytes(&self) -> usize {
        self.codes.bytes()
    }

    /// Rebuilds the 8-bit screen from the stored descriptors (when the exact search takes over).
    pub(crate) fn rebuild_screen(&mut self) {
        let mut codes = Codes::default();
        codes.reserve(self.len(), self.spec.dim);
        for row in self.data.chunks_exact(self.spec.dim) {
            codes.push(row);
        }
        self.codes = codes;
    }

    /// Drops the 8-bit screen (the approximate index answers instead).
    pub(crate) fn drop_screen(&mut self) {
        self.codes = Codes::default();
    }

    /// Reserves room for `additional` more records (avoids re-allocating a large map while it grows).
    pub fn reserve(&mut self, additional: usize) {
        self.seqs.reserve(additional);
        self.stamps.reserve(additional);
        self.norms.reserve(additional);
        self.rec_sessions.reserve(additional);
        self.data.reserve(additional.saturating_mul(self.spec.dim));
        if !self.deferred
            && self.ann.is_none()
            && !self.index.kind.approximate_at(usize::MAX, self.spec.dim)
        {
            self.codes.reserve(additional, self.spec.dim);
        }
    }

    /// Checks that `append(seq, _, descriptor)` would succeed, without changing the map.
    pub fn check_append(&self, seq: u64, descriptor: &[f32]) -> Result<(), MapError> {
        if descriptor.len() != self.spec.dim {
            return Err(MapError::WrongDim {
                seq,
                got: descriptor.len(),
                expected: self.spec.dim,
                model: self.spec.model.clone(),
                layer: self.spec.layer.clone(),
            });
        }
        if let Some(position) = descriptor.iter().position(|v| !v.is_finite()) {
            let value = descriptor.get(position).copied().unwrap_or(f32::NAN);
            return Err(MapError::NonFinite { seq, position, value });
        }
        if self.precision == Precision::F16
            && let Some(position) = descriptor.iter().position(|v| v.abs() > F16_MAX)
        {
            let value = descriptor.get(position).copied().unwrap_or(f32::NAN);
            return Err(MapError::OutOfRange { seq, position, value });
        }
        if let Some((first, last)) = self.seq_range()
            && seq <= last
        {
            if self.position(seq).is_some() {
                return Err(MapError::DuplicateSeq { seq, len: self.len(), first, last });
            }
            return Err(MapError::OutOfOrder { seq, last });
        }
        if let Some(s) = self.sessions.last()
            && seq < s.seq_base
        {
            return Err(MapError::BadSession {
                id: s.id,
                name: s.name.clone(),
                reason: format!("seq {seq} is below the map session's first seq {}", s.seq_base),
            });
        }
        Ok(())
    }

    /// The map's sessions, by id (empty for a map without a session table: all its records are
    /// then one map session, id 0).
    pub fn sessions(&self) -> &[Session] {
        &self.sessions
    }

    /// The map session appends go to: the one of the highest id in the map's session table.
    pub fn current_session(&self) -> Option<&Session> {
        self.sessions.last()
    }

    /// Adds a map session named `name`, started at `start_unix_ns`, to the session table with the
    /// next id: the records appended while it has the highest id belong to it, and its frame 0 is
    /// stored as the seq after the map's last (0 in an empty map). Refuses an invalid name or one
    /// already in the map.
    pub fn start_session(&mut self, name: &str, start_unix_ns: u64) -> Result<&Session, MapError> {
        let seq_base = self.seq_range().map_or(0, |(_, l)| l.saturating_add(1));
        let id = u32::try_from(self.sessions.len()).unwrap_or(u32::MAX);
        self.push_session(Session { id, name: name.to_owned(), start_unix_ns, seq_base })?;
        Ok(self.sessions.last().unwrap_or_else(|| unreachable!("just pushed")))
    }

    /// Checks that `s` may be appended to the map's session table: the table's next id, a valid
    /// name not in the map, a first seq above the map's last.
    pub fn check_session(&self, s: &Session) -> Result<(), MapError> {
        validate_session_name(&s.name)?;
        let bad = |reason: String| MapError::BadSession { id: s.id, name: s.name.clone(), reason };
        if self.sessions.is_empty() && !self.is_empty() {
            return Err(bad(format!("the map holds {} records of no map session", self.len())));
        }
        if s.id as usize != self.sessions.len() {
            return Err(bad(format!(
                "its id must be {}, the next of the map's session table",
                self.sessions.len()
            )));
        }
        if let Some(o) = self.sessions.iter().find(|o| o.name == s.name) {
            return Err(MapError::DuplicateSession { name: s.name.clone(), id: o.id });
        }
        if let Some((_, last)) = self.seq_range()
            && s.seq_base <= last
        {
            return Err(bad(format!(
                "its first seq {} is not above the map's last seq {last}",
                s.seq_base
            )));
        }
        Ok(())
    }

    /// Appends a map session checked by [`Map::check_session`].
    pub(crate) fn push_session(&mut self, s: Session) -> Result<(), MapError> {
        self.check_session(&s)?;
        self.sessions.push(s);
        self.session_starts.push(self.len());
        Ok(())
    }

    /// The links between the map's places ([`Link`]: the sequence matcher's accepted closures
    /// between two of them), in increasing order of `(seq, to)`. Memory: 16 bytes a link.
    pub fn links(&self) -> &[Link] {
        &self.links
    }

    /// Checks that `links`, in this order, may follow the map's links: each joins a stored
    /// place `seq` to an older stored place `to`, and the links are in increasing order of
    /// `(seq, to)` (a frame's closures are decided in seq order), after the map's last, so none
    /// is there twice. O(1) a link besides the two seq look-ups.
    pub fn check_links(&self, links: &[Link]) -> Result<(), MapError> {
        let mut last = self.links.last().copied();
        for l in links {
            let bad = |reason: String| MapError::BadLink { link: *l, reason };
            if l.to >= l.seq {
                return Err(bad("a link goes from a place to an older one".into()));
            }
            for s in [l.seq, l.to] {
                if self.position(s).is_none() {
                    return Err(bad(format!("seq {s} is not a place of the map")));
                }
            }
            match last {
                Some(p) if p == *l => return Err(bad("it is in the map already".into())),
                Some(p) if (p.seq, p.to) > (l.seq, l.to) => {
                    return Err(bad(format!(
                        "it comes after {p}: links are in increasing order of (seq, to)"
                    )));
                }
                _ => {}
            }
            last = Some(*l);
        }
        Ok(())
    }

    /// Adds links, refused (the map unchanged) unless [`Map::check_links`] accepts them.
    pub fn add_links(&mut self, links: &[Link]) -> Result<(), MapError> {
        self.check_links(links)?;
        self.links.extend_from_slice(links);
        Ok(())
    }

    /// The map session a seq belongs to (or would: the one of the highest id whose first seq is
    /// not above it).
    pub fn session_of(&self, seq: u64) -> Option<&Session> {
        let k = self.sessions.partition_point(|s| s.seq_base <= seq);
        self.sessions.get(k.checked_sub(1)?)
    }

    /// The insertion indices of the records of the map session `seq` belongs to (the whole map
    /// when it has no session table).
    fn session_rows(&self, seq: u64) -> std::ops::Range<usize> {
        let k = self.sessions.partition_point(|s| s.seq_base <= seq);
        let start = k.checked_sub(1).and_then(|i| self.session_starts.get(i)).copied();
        let end = self.session_starts.get(k).copied().unwrap_or(self.len());
        start.unwrap_or(0)..end
    }

    /// The insertion indices of map session `id`'s records.
    pub fn session_range(&self, id: u32) -> Option<std::ops::Range<usize>> {
        let i = id as usize;
        let start = *self.session_starts.get(i)?;
        Some(start..self.session_starts.get(i + 1).copied().unwrap_or(self.len()))
    }

    /// The row of each map session's first record, by session id (a session with no record
    /// yet starts at the map's end): where the map's traversals meet, places consecutive in the
    /// map that need not be near each other in the world.
    pub fn session_starts(&self) -> &[usize] {
        &self.session_starts
    }

    /// Appends a record; fails (leaving the map unchanged) on a wrong dim, a NaN or infinite
    /// value (or, at f16, one beyond its range), a seq already present, or a seq not greater than
    /// the last one. At f16 the values are rounded to f16 before they are stored. With an
    /// approximate index the record is one of its unindexed rows ([`Map::unindexed`], searched
    /// exactly), which go to the graph [`ANN_BATCH`] at a time, and `auto` builds the graph at
    /// its size; an index failure is returned with the record stored (and the map answering
    /// exactly).
    pub fn append(
        &mut self,
        seq: u64,
        timestamp_ns: u64,
        descriptor: &[f32],
    ) -> Result<(), MapError> {
        let session = self.sessions.len().saturating_sub(1) as u32;
        self.append_in(session, seq, timestamp_ns, descriptor)
    }

    /// [`Map::append`] of a record that names its map session, which must be the one appends go
    /// to, the highest id of the session table (a map without a session table takes only records
    /// of the first map session).
    pub(crate) fn append_in(
        &mut self,
        session: u32,
        seq: u64,
        timestamp_ns: u64,
        descriptor: &[f32],
    ) -> Result<(), MapError> {
        let current = self.sessions.len().checked_sub(1).map_or(u32::MAX, |i| i as u32);
        if session != current && !(self.sessions.is_empty() && session == 0) {
            return Err(MapError::WrongSession { seq, session, current });
        }
        self.check_append(seq, descriptor)?;
        let start = self.data.len();
        match self.precision {
            Precision::F32 => self.data.extend_from_slice(descriptor),
            p => self.data.extend(descriptor.iter().map(|&v| p.round(v))),
        }
        let stored = self.data.get(start..).unwrap_or_default();
        let one = MatRef::shape_checked(stored, 1, self.spec.dim)?;
        self.norms.extend(squared_norms(one));
        self.seqs.push(seq);
        self.stamps.push(timestamp_ns);
        self.rec_sessions.push(session);
        self.after_append()
    }

    /// The search structure for the row at the map's end: the 8-bit screen takes it; with a
    /// graph, the unindexed rows go to it when [`ANN_BATCH`] of them wait; under `auto` the
    /// graph is built when the map reaches its size.
    fn after_append(&mut self) -> Result<(), MapError> {
        let i = self.len() - 1;
        let d = self.spec.dim;
        let row = self.data.get(i * d..(i + 1) * d).unwrap_or_default();
        if self.deferred {
            return Ok(());
        }
        if let Some(ann) = self.ann.as_ref() {
            if self.len() - ann.len() >= ANN_BATCH {
                return self.index_appended();
            }
        } else if self.index.kind.approximate_at(self.len(), d) {
            self.start_ann(None)?;
        } else {
            self.codes.push(row);
        }
        Ok(())
    }

    /// Adds the unindexed rows ([`Map::unindexed`]: the rows past the graph's end, fewer than
    /// [`ANN_BATCH`]) to the graph, concurrently on rayon's pool. Queries scan unindexed rows
    /// exactly, so this changes no answer, only the cost of the queries that follow: a caller
    /// that appends several rows before it queries (the mapper, one call per batch of arrived
    /// frames) adds them on every core. An index failure drops the graph (leaving the map
    /// searched exactly) and is returned. Nothing to do on an exact map.
    pub fn index_appended(&mut self) -> Result<(), MapError> {
        let Some(ann) = self.ann.as_mut() else { return Ok(()) };
        let from = ann.len();
        let rows = MatRef::trusted(&self.data, self.seqs.len(), self.spec.dim);
        if let Err(e) = ann.extend(rows, from) {
            self.ann = None;
            self.rebuild_screen();
            return Err(e.into());
        }
        Ok(())
    }

    /// Position (insertion index) of the record with this seq.
    pub fn position(&self, seq: u64) -> Option<usize> {
        self.seqs.binary_search(&seq).ok()
    }

    /// The record at insertion index `i`.
    pub fn record_at(&self, i: usize) -> Option<RecordRef<'_>> {
        let d = self.spec.dim;
        Some(RecordRef {
            seq: *self.seqs.get(i)?,
            timestamp_ns: *self.stamps.get(i)?,
            descriptor: self.data.get(i * d..(i + 1) * d)?,
            session: *self.rec_sessions.get(i)?,
        })
    }

    /// The record with this seq.
    pub fn get(&self, seq: u64) -> Option<RecordRef<'_>> {
        self.record_at(self.position(seq)?)
    }

    /// All records in insertion (= seq) order.
    pub fn records(&self) -> impl ExactSizeIterator<Item = RecordRef<'_>> + '_ {
        self.seqs
            .iter()
            .zip(&self.stamps)
            .zip(self.data.chunks_exact(self.spec.dim))
            .zip(&self.rec_sessions)
            .map(|(((&seq, &timestamp_ns), descriptor), &session)| RecordRef {
                seq,
                timestamp_ns,
                descriptor,
                session,
            })
    }

    /// All descriptors as one `len × dim` matrix (row `i` = record at insertion index `i`).
    pub fn descriptors(&self) -> MatRef<'_> {
        // The map's invariant: data.len() == len * dim, dim >= 1, every value finite.
        MatRef::trusted(&self.data, self.len(), self.spec.dim)
    }

    pub(crate) fn unknown(&self, seq: u64) -> MapError {
        MapError::UnknownSeq { seq, len: self.len(), first_last: self.seq_range() }
    }

    pub(crate) fn to_matches(&self, list: Vec<crate::Neighbour>) -> Vec<Match> {
        list.into_iter()
            .filter_map(|n| {
                Some(Match {
                    seq: *self.seqs.get(n.index)?,
                    timestamp_ns: *self.stamps.get(n.index)?,
                    distance: n.distance,
                })
            })
            .collect()
    }

    /// Searches the records of insertion index `< end` accepted by `allowed(index)`.
    fn search(
        &self,
        query: &[f32],
        k: usize,
        end: usize,
        allowed: impl Fn(usize) -> bool + Sync,
    ) -> Result<Vec<Match>, MapError> {
        MatRef::new(query, 1, query.len())?;
        if let Some(ann) = &self.ann {
            return Ok(self.to_matches(self.approx_knn(ann, query, k, end, &allowed)?));
        }
        let mut lists =
            self.screened(&[Query { values: query, end }], k, f64::INFINITY, |_, r| allowed(r));
        Ok(self.to_matches(lists.pop().unwrap_or_default()))
    }

    /// The exact k-NN of each query over the map (the 8-bit screen, then exact re-scoring).
    pub(crate) fn screened(
        &self,
        queries: &[Query<'_>],
        k: usize,
        max_d2: f64,
        allowed: impl Fn(usize, usize) -> bool + Sync,
    ) -> Vec<Vec<crate::Neighbour>> {
        knn_screened(queries, self.descriptors(), &self.norms, &self.codes, k, max_d2, allowed)
    }

    /// The `k` records nearest to stored record `seq`, other than those of its own map session
    /// whose seq is within `exclude_window` of it in either direction (`|s − seq| <=
    /// exclude_window`; the record itself is always excluded; a record of another map session
    /// never is). Sorted by
    /// distance, ties by lower seq.
    pub fn knn_by_seq(
        &self,
        seq: u64,
        k: usize,
        exclude_window: u64,
    ) -> Result<Vec<Match>, MapError> {
        let Some(rec) = self.get(seq) else { return Err(self.unknown(seq)) };
        let seqs = &self.seqs;
        let own = self.session_rows(seq);
        self.search(rec.descriptor, k, self.len(), |r| {
            !own.contains(&r) || seqs.get(r).is_some_and(|&s| s.abs_diff(seq) > exclude_window)
        })
    }

    /// The `k` records nearest to `descriptor` ("where am I?"), over the whole map.
    pub fn knn_by_descriptor(&self, descriptor: &[f32], k: usize) -> Result<Vec<Match>, MapError> {
        if descriptor.len() != self.spec.dim {
            return Err(MapError::Query(IndexError::DimMismatch {
                queries: descriptor.len(),
                refs: self.spec.dim,
            }));
        }
        self.search(descriptor, k, self.len(), |_| true)
    }

    /// The loop-closure queries of stored `seqs`: each record's descriptor (in place: nothing is
    /// copied) with the [`Map::loop_candidates`] it may match. Fails on a seq not in the map.
    pub(crate) fn loop_queries(
        &self,
        seqs: &[u64],
        exclude_window: u64,
    ) -> Result<Vec<Query<'_>>, MapError> {
        seqs.iter()
            .map(|&seq| {
                let Some(rec) = self.get(seq) else { return Err(self.unknown(seq)) };
                Ok(Query { values: rec.descriptor, end: self.loop_candidates(seq, exclude_window) })
            })
            .collect()
    }

    /// Number of records that `seq` may match under the loop-closure rule: every record of a
    /// map session of a lower id than its own, and those of its own with
    /// `s + exclude_window < seq` (a prefix of the map: a map session's records are contiguous,
    /// in id order, and seqs increase).
    pub fn loop_candidates(&self, seq: u64, exclude_window: u64) -> usize {
        let older = self.seqs.partition_point(|&s| s.saturating_add(exclude_window) < seq);
        older.max(self.session_rows(seq).start)
    }

    /// The loop-closure rule, the same as `dejavu eval`'s single-run matching: the nearest
    /// neighbour of stored record `seq` among the [`Map::loop_candidates`] (records of map sessions
    /// of lower ids, and of its own those with `s + exclude_window < seq`: strictly smaller seqs,
    /// and not among the `exclude_window` seqs just below), accepted when its distance is `<=
    /// threshold`. `Ok(None)` when there is no candidate or the nearest is farther. With dense seqs
    /// `0, 1, 2, ...` this is exactly `knn_single_run(.., exclude_recent = exclude_window)`.
    pub fn detect_loop(
        &self,
        seq: u64,
        exclude_window: u64,
        threshold: f32,
    ) -> Result<Option<Match>, MapError> {
        Ok(self.detect_loops(&[seq], exclude_window, threshold)?.pop().flatten())
    }

    /// [`Map::detect_loop`] for several stored records at once, one result per seq in order.
    pub fn detect_loops(
        &self,
        seqs: &[u64],
        exclude_window: u64,
        threshold: f32,
    ) -> Result<Vec<Option<Match>>, MapError> {
        // Rows provably farther than the threshold are not re-scored (the screen's `max_d2`).
        let max_d2 = f64::from(threshold).max(0.0).powi(2);
        Ok(self
            .nearest_older_within(seqs, exclude_window, max_d2)?
            .into_iter()
            .map(|m| m.filter(|m| m.distance <= threshold))
            .collect())
    }

    /// The nearest neighbour under the loop-closure rule, whatever its distance.
    pub fn nearest_older(&self, seq: u64, exclude_window: u64) -> Result<Option<Match>, MapError> {
        Ok(self.nearest_older_many(&[seq], exclude_window)?.pop().flatten())
    }

    /// [`Map::nearest_older`] for several stored records in one pass over the map: the codes are
    /// read from memory once per group of queries. The dot products grow with the batch
    /// (4 frames cost ~2.2 single ones at 1000 × 50176: docs/PERFORMANCE.md, Index).
    pub fn nearest_older_many(
        &self,
        seqs: &[u64],
        exclude_window: u64,
    ) -> Result<Vec<Option<Match>>, MapError> {
        self.nearest_older_within(seqs, exclude_window, f64::INFINITY)
    }

    /// [`Map::nearest_older_many`], where a nearest neighbour farther than `sqrt(max_d2)` may be
    /// reported as `None` (or as itself).
    fn nearest_older_within(
        &self,
        seqs: &[u64],
        exclude_window: u64,
        max_d2: f64,
    ) -> Result<Vec<Option<Match>>, MapError> {
        let queries = self.loop_queries(seqs, exclude_window)?;
        if let Some(ann) = &self.ann {
            return queries
                .iter()
                .map(|q| {
                    let l = self.approx_knn(ann, q.values, 1, q.end, &|_| true)?;
                    Ok(self.to_matches(l).into_iter().next())
                })
                .collect();
        }
        // Each query's `end` is the loop-closure rule's prefix: no other filter.
        let lists = self.screened(&queries, 1, max_d2, |_, _| true);
        Ok(lists.into_iter().map(|l| self.to_matches(l).into_iter().next()).collect())
    }
}
