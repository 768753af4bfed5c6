//! The approximate index: an HNSW graph (the `usearch` crate) over the map's descriptors, whose
//! candidates the map re-ranks exactly (`crate::approx`). Choice, parameters and figures:
//! `docs/algorithms/search.md` (Approximate index).
//!
//! Keys are the map's insertion indices. The graph stores the vectors at [`AnnParams::quantization`]
//! (8-bit codes by default, [`GraphPrecision::I8`]: a quarter of the memory of f32 and the
//! fastest distances; the exact re-ranking makes the returned distances exact whatever the
//! graph's precision).

use std::fmt;
use std::str::FromStr;

use rayon::prelude::*;
use usearch::{Index, IndexOptions as NativeOptions, MetricKind, ScalarKind};

use crate::search::MatRef;

/// Precision of the vectors the graph holds (its own copy: the map keeps its exact values and
/// re-ranks the graph's candidates on them).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GraphPrecision {
    /// IEEE binary32 (4 bytes a value).
    F32,
    /// IEEE binary16 (2 bytes a value).
    F16,
    /// 8-bit codes (1 byte a value): `round(x · s)` clamped to ±127, one scale `s` for the
    /// whole graph (127 over the largest magnitude of the rows it was first built over), so
    /// that the graph's squared distances are those of the codes, in proportion to the
    /// values' own (docs/algorithms/search.md, Approximate index).
    #[default]
    I8,
}

impl GraphPrecision {
    /// The index meta's code (1 = f32, 2 = f16, 3 = i8).
    pub(crate) fn code(self) -> u32 {
        match self {
            Self::F32 => 1,
            Self::F16 => 2,
            Self::I8 => 3,
        }
    }

    /// The precision of a meta code.
    pub(crate) fn from_code(code: u32) -> Option<Self> {
        [Self::F32, Self::F16, Self::I8].into_iter().find(|p| p.code() == code)
    }
}

impl fmt::Display for GraphPrecision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
            Self::I8 => "i8",
        })
    }
}

/// A graph precision text that is not `f32`, `f16` or `i8`.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("invalid graph precision {text:?}: expected f32, f16 or i8")]
pub struct GraphPrecisionParseError {
    /// The rejected text.
    pub text: String,
}

impl FromStr for GraphPrecision {
    type Err = GraphPrecisionParseError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "f32" => Ok(Self::F32),
            "f16" => Ok(Self::F16),
            "i8" => Ok(Self::I8),
            _ => Err(GraphPrecisionParseError { text: s.to_owned() }),
        }
    }
}

/// Largest code magnitude of [`GraphPrecision::I8`].
const CODE_MAX: f32 = 127.0;

/// Rows below which an 8-bit graph whose new rows exceed its scale's range is rebuilt at the
/// wider scale (at most a few tenths of a second there); a larger graph keeps its scale and
/// clamps the values beyond it, which only makes the graph's distances to those rows
/// approximate (the candidates are re-ranked exactly).
pub const RESCALE_MAX_ROWS: usize = 4096;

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
/// of a 256-d map answers in under a millisecond (docs/PERFORMANCE.md, Map at scale: 0.40 ms
/// p50 at 10^4 places, 4.3 ms at 10^5, 57 ms at 10^6), is exact, and needs no index building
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
    pub quantization: GraphPrecision,
    /// The graph holds each descriptor's first `n` values only (`None`: all of them), and its
    /// candidates are re-ranked on all of them. For descriptors whose leading values carry most
    /// of their variance (a PCA projection without whitening) the walk in fewer dimensions
    /// finds more of the true nearest at the same effort; for nearly isotropic ones (whitened)
    /// it loses them (docs/algorithms/search.md, "The graph's values").
    pub leading_values: Option<usize>,
}

impl Default for AnnParams {
    fn default() -> Self {
        Self {
            connectivity: 16,
            expansion_add: 128,
            expansion_search: 64,
            candidates: 64,
            quantization: GraphPrecision::I8,
            leading_values: None,
        }
    }
}

impl AnnParams {
    /// Values of a `dim`-value descriptor the graph holds (`leading_values` within `1..=dim`).
    pub fn graph_dim(&self, dim: usize) -> usize {
        self.leading_values.map_or(dim, |n| n.clamp(1, dim.max(1)))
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
    /// Values the graph holds of each row: its first `dim` ([`AnnParams::graph_dim`]).
    dim: usize,
    /// Threads the graph holds insertion contexts for (0: none reserved by this process).
    threads: usize,
    /// The 8-bit codes' scale ([`GraphPrecision::I8`]; 0 until the first rows set it).
    scale: f32,
}

impl fmt::Debug for Ann {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Ann")
            .field("len", &self.len())
            .field("params", &self.params)
            .field("dim", &self.dim)
            .field("scale", &self.scale)
            .finish()
    }
}

impl Ann {
    fn options(dim: usize, params: &AnnParams) -> NativeOptions {
        NativeOptions {
            dimensions: params.graph_dim(dim),
            metric: MetricKind::L2sq,
            quantization: match params.quantization {
                GraphPrecision::F32 => ScalarKind::F32,
                GraphPrecision::F16 => ScalarKind::F16,
                GraphPrecision::I8 => ScalarKind::I8,
            },
            connectivity: params.connectivity,
            expansion_add: params.expansion_add,
            expansion_search: params.expansion_search.max(params.candidates),
            multi: false,
        }
    }

    /// An empty graph for `dim`-value rows (holding their first [`AnnParams::graph_dim`]).
    pub(crate) fn new(dim: usize, params: AnnParams) -> Result<Self, AnnError> {
        let index = Index::new(&Self::options(dim, &params)).map_err(native)?;
        Ok(Self { index, params, dim: params.graph_dim(dim), threads: 0, scale: 0.0 })
    }

    /// The values of `row` the graph holds (its first [`Ann::dim`]).
    fn lead<'a>(&self, row: &'a [f32]) -> &'a [f32] {
        row.get(..self.dim).unwrap_or(row)
    }

    /// Values the graph holds of each row.
    pub(crate) fn dim(&self) -> usize {
        self.dim
    }

    /// A graph over every row of `rows`, built on rayon's pool (rows inserted concurrently).
    pub(crate) fn build(rows: MatRef<'_>, params: AnnParams) -> Result<Self, AnnError> {
        let mut ann = Self::new(rows.dim(), params)?;
        ann.extend(rows, 0)?;
        Ok(ann)
    }

    /// Inserts rows `from..` of `rows` (keys = row indices) concurrently, on rayon's pool. The
    /// capacity grows geometrically (at least doubling), so a map that adds its rows in small
    /// batches does not re-allocate the graph at every batch. An 8-bit graph takes its scale
    /// from its first rows, and one of fewer than [`RESCALE_MAX_ROWS`] rows whose new rows
    /// exceed its range is rebuilt over `0..` at the wider scale.
    pub(crate) fn extend(&mut self, rows: MatRef<'_>, from: usize) -> Result<(), AnnError> {
        let n = rows.rows();
        if from >= n {
            return Ok(());
        }
        if self.params.quantization == GraphPrecision::I8 {
            let largest = max_abs(rows, from..n, self.dim);
            if self.scale == 0.0 {
                self.scale = scale_for(largest);
            } else if (largest * self.scale).round() > CODE_MAX && self.len() < RESCALE_MAX_ROWS {
                let mut wider = Self::new(rows.dim(), self.params)?;
                wider.scale = scale_for(max_abs(rows, 0..n, self.dim));
                wider.insert(rows, 0)?;
                *self = wider;
                return Ok(());
            }
        }
        self.insert(rows, from)
    }

    /// Inserts rows `from..` of `rows` at the graph's scale, growing its capacity.
    fn insert(&mut self, rows: MatRef<'_>, from: usize) -> Result<(), AnnError> {
        let n = rows.rows();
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
            let r = self.lead(r);
            match self.params.quantization {
                GraphPrecision::I8 => self.index.add(i as u64, &self.codes(r)),
                _ => self.index.add(i as u64, r),
            }
            .map_err(native)
        })
    }

    /// The 8-bit codes of `v`'s leading values at the graph's scale.
    fn codes(&self, v: &[f32]) -> Vec<i8> {
        self.lead(v)
            .iter()
            .map(|&x| (x * self.scale).round().clamp(-CODE_MAX, CODE_MAX) as i8)
            .collect()
    }

    /// The 8-bit codes' scale (0 for a graph of floats, or an 8-bit graph given no rows yet).
    pub(crate) fn scale(&self) -> f32 {
        self.scale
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
        let keep = |k: u64| usize::try_from(k).is_ok_and(&allowed);
        let m = match self.params.quantization {
            GraphPrecision::I8 => self.index.filtered_search(&self.codes(q)[..], count, keep),
            _ => self.index.filtered_search(self.lead(q), count, keep),
        }
        .map_err(native)?;
        Ok(m.keys.into_iter().filter_map(|k| usize::try_from(k).ok()).collect())
    }

    /// Whether the graph holds `row` as the vector of `key` (at its precision: the same 8-bit
    /// codes, or floats within the rounding of f16); `None` when it holds no vector for `key`.
    pub(crate) fn holds(&self, key: usize, row: &[f32]) -> Option<bool> {
        let row = self.lead(row);
        if self.params.quantization == GraphPrecision::I8 {
            let mut got = vec![0i8; row.len()];
            let n = self.index.get(key as u64, &mut got[..]).ok()?;
            return (n > 0).then(|| got == self.codes(row));
        }
        let mut got = vec![0f32; row.len()];
        let n = self.index.get(key as u64, &mut got).ok()?;
        (n > 0).then(|| {
            got.iter().zip(row).all(|(a, b)| (a - b).abs() <= 1e-3 * b.abs().max(1e-3) + 1e-6)
        })
    }

    /// Writes the graph to `path` (the native format).
    pub(crate) fn save(&self, path: &str) -> Result<(), AnnError> {
        self.index.save(path).map_err(native)
    }

    /// Reads a graph written by [`Ann::save`], for `dim`-value rows with `params` (and the
    /// 8-bit codes' `scale` it was saved with); fails when the file holds vectors of another
    /// length ([`AnnParams::graph_dim`]) or quantisation.
    pub(crate) fn load(
        path: &str,
        dim: usize,
        params: AnnParams,
        scale: f32,
    ) -> Result<Self, AnnError> {
        let mut ann = Self::new(dim, params)?;
        ann.scale = scale;
        ann.index.load(path).map_err(native)?;
        let (d, q) = (ann.index.dimensions(), ann.index.scalar_kind());
        let want = Self::options(dim, &params).quantization;
        if d != ann.dim || q != want {
            return Err(AnnError(format!(
                "holds {d}-d vectors at {q:?}, the map needs {}-d at {want:?}",
                ann.dim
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
        let mut ann = Self::new(dim, self.params)?;
        ann.index.load_from_buffer(&buf).map_err(native)?;
        ann.scale = self.scale;
        Ok(ann)
    }
}

/// The largest magnitude among the first `dim` values of rows `range` of `rows`.
fn max_abs(rows: MatRef<'_>, range: std::ops::Range<usize>, dim: usize) -> f32 {
    range
        .filter_map(|i| rows.row(i))
        .flat_map(|r| r.iter().take(dim))
        .fold(0f32, |m, &x| m.max(x.abs()))
}

/// The scale that codes `largest` as [`CODE_MAX`] (1 for rows of zeros).
fn scale_for(largest: f32) -> f32 {
    if largest > 0.0 && largest.is_finite() { CODE_MAX / largest } else { 1.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` rows of `dim` values in [-amp, amp] (a fixed sequence).
    fn rows(n: usize, dim: usize, amp: f32) -> Vec<f32> {
        let mut x = 0x2545_f491_u32;
        (0..n * dim)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                amp * (f32::from((x >> 16) as u16) / 32767.5 - 1.0)
            })
            .collect()
    }

    #[test]
    fn an_8bit_graph_takes_its_scale_from_its_first_rows_and_widens_it_while_small() {
        let dim = 8;
        let mut data = rows(100, dim, 0.5);
        let mut ann =
            Ann::build(MatRef::trusted(&data, 100, dim), AnnParams::default()).expect("graph");
        let first = max_abs(MatRef::trusted(&data, 100, dim), 0..100, dim);
        assert_eq!(ann.scale(), CODE_MAX / first);
        // rows within the range keep the scale
        data.extend(rows(1, dim, 0.1));
        ann.extend(MatRef::trusted(&data, 101, dim), 100).expect("extend");
        assert_eq!(ann.scale(), CODE_MAX / first);
        // a row twice as large: the graph of 101 rows is rebuilt at the wider scale
        let mut big = vec![0.0; dim];
        big[3] = 2.0 * first;
        data.extend(&big);
        ann.extend(MatRef::trusted(&data, 102, dim), 101).expect("extend");
        assert_eq!(ann.scale(), CODE_MAX / (2.0 * first));
        assert_eq!(ann.len(), 102);
        for (i, r) in data.chunks(dim).enumerate() {
            assert_eq!(ann.holds(i, r), Some(true), "row {i} at the new scale");
        }
        assert_eq!(ann.candidates(&big, 1, |_| true).expect("search"), vec![101]);
    }

    #[test]
    fn a_large_8bit_graph_keeps_its_scale_and_clamps_the_values_beyond_it() {
        let dim = 4;
        let n = RESCALE_MAX_ROWS;
        let mut data = rows(n, dim, 0.5);
        let mut ann =
            Ann::build(MatRef::trusted(&data, n, dim), AnnParams::default()).expect("graph");
        let scale = ann.scale();
        let big = [3.0, -3.0, 0.0, 0.0];
        data.extend(big);
        ann.extend(MatRef::trusted(&data, n + 1, dim), n).expect("extend");
        assert_eq!((ann.scale(), ann.len()), (scale, n + 1), "no rebuild");
        assert_eq!(ann.codes(&big), vec![127, -127, 0, 0], "clamped");
        assert_eq!(ann.holds(n, &big), Some(true));
        assert_eq!(ann.holds(n, &[0.0; 4]), Some(false));
        assert_eq!(ann.candidates(&big, 1, |_| true).expect("search"), vec![n]);
    }

    #[test]
    fn graphs_of_floats_hold_their_rows_within_rounding_and_have_no_scale() {
        let dim = 8;
        let data = rows(50, dim, 0.5);
        for q in [GraphPrecision::F32, GraphPrecision::F16] {
            let params = AnnParams { quantization: q, ..AnnParams::default() };
            let ann = Ann::build(MatRef::trusted(&data, 50, dim), params).expect("graph");
            assert_eq!(ann.scale(), 0.0);
            assert_eq!(ann.holds(7, &data[7 * dim..8 * dim]), Some(true), "{q}");
            assert_eq!(ann.holds(7, &data[8 * dim..9 * dim]), Some(false), "{q}");
            assert_eq!(ann.holds(50, &data[..dim]), None, "{q}: no such key");
        }
    }

    #[test]
    fn a_graph_of_leading_values_holds_and_finds_rows_by_their_first_values() {
        let (n, dim) = (200, 8);
        let data = rows(n, dim, 0.5);
        for q in [GraphPrecision::I8, GraphPrecision::F16] {
            let params =
                AnnParams { leading_values: Some(3), quantization: q, ..AnnParams::default() };
            let ann = Ann::build(MatRef::trusted(&data, n, dim), params).expect("graph");
            assert_eq!(ann.dim(), 3, "{q}");
            if q == GraphPrecision::I8 {
                let lead = max_abs(MatRef::trusted(&data, n, dim), 0..n, 3);
                assert_eq!(ann.scale(), CODE_MAX / lead, "the scale of the leading values");
            }
            let row = &data[7 * dim..8 * dim];
            let (mut tail, mut head) = (row.to_vec(), row.to_vec());
            tail[5] += 0.3;
            head[0] += 0.3;
            assert_eq!(ann.holds(7, row), Some(true), "{q}");
            assert_eq!(
                ann.holds(7, &tail),
                Some(true),
                "{q}: the values past the third are not held"
            );
            assert_eq!(ann.holds(7, &head), Some(false), "{q}");
            assert!(ann.candidates(row, 5, |_| true).expect("search").contains(&7), "{q}");
        }
        let p = |n| AnnParams { leading_values: n, ..AnnParams::default() };
        assert_eq!(
            [p(None), p(Some(0)), p(Some(3)), p(Some(99))].map(|p| p.graph_dim(8)),
            [8, 1, 3, 8]
        );
    }

    #[test]
    fn graph_precisions_round_trip_through_their_codes_and_texts() {
        for p in [GraphPrecision::F32, GraphPrecision::F16, GraphPrecision::I8] {
            assert_eq!(GraphPrecision::from_code(p.code()), Some(p));
            assert_eq!(p.to_string().parse::<GraphPrecision>(), Ok(p));
        }
        assert_eq!(GraphPrecision::from_code(0), None);
        let e = "int4".parse::<GraphPrecision>().expect_err("refused");
        assert!(e.to_string().contains("int4"), "{e}");
    }
}
