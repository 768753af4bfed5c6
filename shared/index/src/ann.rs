//! The approximate index: an HNSW graph (the `usearch` crate) over the map's descriptors, whose
//! candidates the map re-ranks exactly (`crate::approx`). Choice, parameters and figures:
//! `docs/algorithms/search.md` (Approximate index).
//!
//! Keys are the map's insertion indices. The graph stores the vectors at [`AnnParams::quantization`]
//! (f16 by default: half the memory of f32; the exact re-ranking makes the returned distances
//! exact whatever the graph's precision).

use std::fmt;
use std::str::FromStr;

use rayon::prelude::*;
use usearch::{Index, IndexOptions as NativeOptions, MetricKind, ScalarKind};

use crate::format::Precision;
use crate::search::MatRef;

/// `mapper.index`: which search answers the map's queries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum IndexKind {
    /// Exact search (the 8-bit screen and exact re-scoring): every answer is the true nearest.
    Exact,
    /// The HNSW graph, its candidates re-ranked exactly.
    Approximate,
    /// Exact while the map is small ([`AUTO_MIN_PLACES`]) or its descriptors long
    /// ([`AUTO_MAX_DIM`]), approximate beyond.
    #[default]
    Auto,
}

/// Places from which `auto` builds and uses the approximate index. Below it the exact search
/// of a 256-d map answers in under a millisecond (docs/PERFORMANCE.md, Map at scale: 0.31 ms
/// p50 at 10^4 places, 3.1 ms at 10^5, 35 ms at 10^6), is exact, and needs no index building
/// nor index file.
pub const AUTO_MIN_PLACES: usize = 20_000;

/// Rows a map holds past its graph's end before the graph takes them
/// ([`crate::Map::index_appended`]), all at once and on every core of rayon's pool: the graph's
/// insert is one thread's search, so adding a batch concurrently is what lets the map insert on
/// more than one core. A query scans the rows past the graph's end exactly (under 64 distances:
/// a few microseconds at 256 values).
pub const ANN_BATCH: usize = 64;

/// Longest descriptors `auto` indexes approximately. Beyond it (e.g. the raw 50 176-d pool5
/// layer) one HNSW insert costs thousands of full-length distances (tens of ms), and such a map
/// does not fit in memory long before the exact search gets slow: project the descriptors first.
pub const AUTO_MAX_DIM: usize = 4096;

impl IndexKind {
    /// Whether a map of `places` places of `dim` values is searched approximately.
    pub fn approximate_at(self, places: usize, dim: usize) -> bool {
        match self {
            Self::Exact => false,
            Self::Approximate => true,
            Self::Auto => places >= AUTO_MIN_PLACES && dim <= AUTO_MAX_DIM,
        }
    }
}

impl fmt::Display for IndexKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Exact => "exact",
            Self::Approximate => "approximate",
            Self::Auto => "auto",
        })
    }
}

/// An index kind text that is not `exact`, `approximate` or `auto`.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("invalid index kind {text:?}: expected exact, approximate or auto")]
pub struct IndexKindParseError {
    /// The rejected text.
    pub text: String,
}

impl FromStr for IndexKind {
    type Err = IndexKindParseError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "exact" => Ok(Self::Exact),
            "approximate" => Ok(Self::Approximate),
            "auto" => Ok(Self::Auto),
            _ => Err(IndexKindParseError { text: s.to_owned() }),
        }
    }
}

/// The HNSW graph's parameters (defaults chosen by `scripts/bench-scale.sh`:
/// docs/algorithms/search.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AnnParams {
    /// Links per node (HNSW `M`; `2M` on the bottom layer).
    pub connectivity: usize,
    /// Candidate list while inserting (`efConstruction`).
    pub expansion_add: usize,
    /// Candidate list while searching (`ef`); at least [`AnnParams::candidates`].
    pub expansion_search: usize,
    /// Candidates taken from the graph and re-ranked exactly, per query (at least the `k`
    /// asked).
    pub candidates: usize,
    /// Precision of the vectors held by the graph (its own copy; the map's exact copy is kept).
    pub quantization: Precision,
}

impl Default for AnnParams {
    fn default() -> Self {
        Self {
            connectivity: 16,
            expansion_add: 128,
            expansion_search: 64,
            candidates: 64,
            quantization: Precision::F16,
        }
    }
}

/// Which index a map keeps, and its parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct IndexOptions {
    /// Exact, approximate or automatic.
    pub kind: IndexKind,
    /// The graph's parameters (used when approximate).
    pub params: AnnParams,
}

impl IndexOptions {
    /// Exact search, whatever the map's size.
    pub fn exact() -> Self {
        Self { kind: IndexKind::Exact, params: AnnParams::default() }
    }
}

/// A failure of the approximate index (the native library's message).
#[derive(Debug, thiserror::Error, Clone, PartialEq, Eq)]
#[error("approximate index: {0}")]
pub struct AnnError(pub String);

fn native(e: impl fmt::Display) -> AnnError {
    AnnError(e.to_string())
}

/// The HNSW graph over rows `0..len` of the map.
pub(crate) struct Ann {
    index: Index,
    params: AnnParams,
    /// Threads the graph holds insertion contexts for (0: none reserved by this process).
    threads: usize,
}

impl fmt::Debug for Ann {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Ann").field("len", &self.len()).field("params", &self.params).finish()
    }
}

impl Ann {
    fn options(dim: usize, params: &AnnParams) -> NativeOptions {
        NativeOptions {
            dimensions: dim,
            metric: MetricKind::L2sq,
            quantization: match params.quantization {
                Precision::F32 => ScalarKind::F32,
                Precision::F16 => ScalarKind::F16,
            },
            connectivity: params.connectivity,
            expansion_add: params.expansion_add,
            expansion_search: params.expansion_search.max(params.candidates),
            multi: false,
        }
    }

    /// An empty graph for `dim`-value vectors.
    pub(crate) fn new(dim: usize, params: AnnParams) -> Result<Self, AnnError> {
        let index = Index::new(&Self::options(dim, &params)).map_err(native)?;
        Ok(Self { index, params, threads: 0 })
    }

    /// A graph over every row of `rows`, built on rayon's pool (rows inserted concurrently).
    pub(crate) fn build(rows: MatRef<'_>, params: AnnParams) -> Result<Self, AnnError> {
        let mut ann = Self::new(rows.dim(), params)?;
        ann.extend(rows, 0)?;
        Ok(ann)
    }

    /// Inserts rows `from..` of `rows` (keys = row indices) concurrently, on rayon's pool. The
    /// capacity grows geometrically (at least doubling), so a map that adds its rows in small
    /// batches does not re-allocate the graph at every batch.
    pub(crate) fn extend(&mut self, rows: MatRef<'_>, from: usize) -> Result<(), AnnError> {
        let n = rows.rows();
        if from >= n {
            return Ok(());
        }
        let cap = self.index.capacity();
        let threads = rayon::current_num_threads().max(1);
        if n > cap || threads > self.threads {
            // (a loaded graph holds the contexts of the process that saved it)
            let want = if n > cap { n.max(cap.saturating_mul(2)).max(1024) } else { cap };
            self.index.reserve_capacity_and_threads(want, threads).map_err(native)?;
            self.threads = threads;
        }
        (from..n).into_par_iter().try_for_each(|i| {
            let r = rows.row(i).ok_or_else(|| AnnError(format!("row {i} out of range")))?;
            self.index.add(i as u64, r).map_err(native)
        })
    }

    /// Changes the search effort (no rebuild).
    pub(crate) fn set_search(&mut self, expansion_search: usize, candidates: usize) {
        self.params.expansion_search = expansion_search;
        self.params.candidates = candidates;
        self.index.change_expansion_search(expansion_search.max(candidates));
    }

    /// Vectors in the graph.
    pub(crate) fn len(&self) -> usize {
        self.index.size()
    }

    /// The parameters it was built with.
    pub(crate) fn params(&self) -> &AnnParams {
        &self.params
    }

    /// Bytes the graph holds in memory (vectors and links).
    pub(crate) fn memory_bytes(&self) -> usize {
        self.index.memory_usage()
    }

    /// Up to `count` candidate keys near `q` among those `allowed`, by the graph's (quantised)
    /// distance.
    pub(crate) fn candidates(
        &self,
        q: &[f32],
        count: usize,
        allowed: impl Fn(usize) -> bool,
    ) -> Result<Vec<usize>, AnnError> {
        // (usearch searches with max(expansion_search, count) candidates)
        let m = self
            .index
            .filtered_search(q, count, |k: u64| usize::try_from(k).is_ok_and(&allowed))
            .map_err(native)?;
        Ok(m.keys.into_iter().filter_map(|k| usize::try_from(k).ok()).collect())
    }

    /// The stored (quantised) vector of `key`, as f32.
    pub(crate) fn vector(&self, key: usize, dim: usize) -> Option<Vec<f32>> {
        let mut out = vec![0f32; dim];
        let n = self.index.get(key as u64, &mut out).ok()?;
        (n > 0).then_some(out)
    }

    /// Writes the graph to `path` (the native format).
    pub(crate) fn save(&self, path: &str) -> Result<(), AnnError> {
        self.index.save(path).map_err(native)
    }

    /// Reads a graph written by [`Ann::save`], for `dim`-value vectors with `params`; fails when
    /// the file holds another dim or quantisation.
    pub(crate) fn load(path: &str, dim: usize, params: AnnParams) -> Result<Self, AnnError> {
        let ann = Self::new(dim, params)?;
        ann.index.load(path).map_err(native)?;
        let (d, q) = (ann.index.dimensions(), ann.index.scalar_kind());
        let want = Self::options(dim, &params).quantization;
        if d != dim || q != want {
            return Err(AnnError(format!(
                "holds {d}-d vectors at {q:?}, the map needs {dim}-d at {want:?}"
            )));
        }
        ann.index.change_expansion_add(params.expansion_add);
        ann.index.change_expansion_search(params.expansion_search.max(params.candidates));
        Ok(ann)
    }

    /// A copy, through the native serialisation.
    pub(crate) fn duplicate(&self, dim: usize) -> Result<Self, AnnError> {
        let mut buf = vec![0u8; self.index.serialized_length()];
        self.index.save_to_buffer(&mut buf).map_err(native)?;
        let ann = Self::new(dim, self.params)?;
        ann.index.load_from_buffer(&buf).map_err(native)?;
        Ok(ann)
    }
}
