//! Exact k-nearest-neighbour search by Euclidean distance, batched as a matrix product.
//!
//! The algorithm is described in `docs/algorithms/search.md`. In short: squared distances are
//! screened as `||q||² + ||r||² − 2 q·r` (clamped at 0) with the dot products computed block by
//! block by one `gemm` call per (query block, reference block); each query keeps its best
//! `k + RERANK_MARGIN` candidates; the survivors are re-scored exactly (`Σ (q_i − r_i)²`
//! accumulated in f64) and the best `k` are returned, sorted by distance, ties broken by the lower
//! reference index. Memory stays bounded by the block sizes, whatever the map's size.

use ndarray::ArrayView2;
use rayon::prelude::*;

use crate::IndexError;

/// Queries handled by one GEMM call (rows of the left operand).
const QUERY_BLOCK: usize = 128;
/// References handled by one GEMM call (columns of the product).
const REF_BLOCK: usize = 1024;
/// Query blocks up to this many rows are screened by streaming dot products instead of a GEMM,
/// over reference blocks of `SMALL_REF_BLOCK` rows (so that both cores share the scan).
const SMALL_QUERY_BLOCK: usize = 8;
const SMALL_REF_BLOCK: usize = 64;
/// Extra candidates kept per query during screening and re-scored exactly: the screening value
/// carries f32 rounding of the GEMM, so near-ties at the k-th place are settled by exact scores.
const RERANK_MARGIN: usize = 8;

/// A borrowed row-major matrix of `rows` vectors of `dim` f32 values each.
///
/// Built only through [`MatRef::new`] (or from an [`ArrayView2`] in standard layout, with the
/// same checks), which checks the shape and that every value is finite, so a `MatRef` handed to
/// [`knn`] is always well formed. [`MatRef::view`] gives it back as an `ndarray` view.
#[derive(Debug, Clone, Copy)]
pub struct MatRef<'a> {
    data: &'a [f32],
    rows: usize,
    dim: usize,
}

impl<'a> MatRef<'a> {
    /// Wraps `data` as `rows × dim`; fails when `dim` is 0, when `data.len() != rows * dim`, or
    /// when any value is NaN or infinite (the error names the row and column).
    pub fn new(data: &'a [f32], rows: usize, dim: usize) -> Result<Self, IndexError> {
        let m = Self::shape_checked(data, rows, dim)?;
        // Branch-free fold per block (vectorises); the position is looked for only on failure.
        let all_finite = data.chunks(4096).all(|c| c.iter().fold(true, |ok, v| ok & v.is_finite()));
        if !all_finite && let Some(pos) = data.iter().position(|v| !v.is_finite()) {
            return Err(IndexError::NonFinite {
                row: pos / dim,
                col: pos % dim,
                value: data.get(pos).copied().unwrap_or(f32::NAN),
            });
        }
        Ok(m)
    }

    /// Wraps `data` as rows of `dim` values (`rows = data.len() / dim`), with the checks of [`MatRef::new`].
    pub fn from_rows(data: &'a [f32], dim: usize) -> Result<Self, IndexError> {
        if dim == 0 {
            return Err(IndexError::ZeroDim);
        }
        Self::new(data, data.len() / dim, dim)
    }

    /// Shape check only: for data whose values were already checked finite (the [`crate::Map`]
    /// checks each descriptor once, on append).
    pub(crate) fn shape_checked(
        data: &'a [f32],
        rows: usize,
        dim: usize,
    ) -> Result<Self, IndexError> {
        if dim == 0 {
            return Err(IndexError::ZeroDim);
        }
        match rows.checked_mul(dim) {
            Some(n) if n == data.len() => Ok(Self { data, rows, dim }),
            _ => Err(IndexError::Shape { len: data.len(), rows, dim }),
        }
    }

    /// For data known to be well formed (the map's own storage).
    pub(crate) fn trusted(data: &'a [f32], rows: usize, dim: usize) -> Self {
        debug_assert!(dim > 0 && data.len() == rows * dim);
        Self { data, rows, dim }
    }

    /// The matrix as an `ndarray` view (no copy).
    pub fn view(&self) -> ArrayView2<'a, f32> {
        ArrayView2::from_shape((self.rows, self.dim), self.data)
            .expect("a MatRef holds rows × dim values (checked when it was built)")
    }

    /// The values, row-major.
    pub fn data(&self) -> &'a [f32] {
        self.data
    }
    /// Number of vectors.
    pub fn rows(&self) -> usize {
        self.rows
    }
    /// Values per vector.
    pub fn dim(&self) -> usize {
        self.dim
    }
    /// Row `i`, or `None` when out of range.
    pub fn row(&self, i: usize) -> Option<&'a [f32]> {
        self.data.get(i.checked_mul(self.dim)?..(i + 1).checked_mul(self.dim)?)
    }
    /// The sub-matrix of rows `start..end` (clamped to the matrix).
    pub(crate) fn slice_rows(&self, start: usize, end: usize) -> MatRef<'a> {
        let end = end.min(self.rows);
        let start = start.min(end);
        MatRef {
            data: self.data.get(start * self.dim..end * self.dim).unwrap_or(&[]),
            rows: end - start,
            dim: self.dim,
        }
    }
}

impl<'a> TryFrom<ArrayView2<'a, f32>> for MatRef<'a> {
    type Error = IndexError;

    /// The view's rows as a `MatRef` (no copy), with the checks of [`MatRef::new`]; fails with
    /// [`IndexError::NotRowMajor`] when the view is not in standard (row-major, contiguous)
    /// layout, e.g. a transposed or strided view.
    fn try_from(m: ArrayView2<'a, f32>) -> Result<Self, IndexError> {
        let (rows, dim) = m.dim();
        let data = m.to_slice().ok_or(IndexError::NotRowMajor { rows, dim })?;
        MatRef::new(data, rows, dim)
    }
}

/// One search result: the reference's row index and its Euclidean distance to the query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    /// Row of the reference matrix.
    pub index: usize,
    /// Euclidean distance `sqrt(Σ (q_i − r_i)²)`.
    pub distance: f32,
}

/// Squared L2 norms of every row, accumulated in f64 over 8 independent lanes (so the loop
/// vectorises), rows in parallel.
pub(crate) fn squared_norms(m: MatRef<'_>) -> Vec<f32> {
    m.data.par_chunks_exact(m.dim).with_min_len(64).map(|r| sum_sq(r) as f32).collect()
}

fn sum_sq(r: &[f32]) -> f64 {
    let mut lanes = [0.0f64; 8];
    let chunks = r.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        for (acc, &v) in lanes.iter_mut().zip(c) {
            *acc += f64::from(v) * f64::from(v);
        }
    }
    lanes.iter().sum::<f64>() + tail.iter().map(|&v| f64::from(v) * f64::from(v)).sum::<f64>()
}

/// Exact squared Euclidean distance (the re-ranking score).
///
/// Differences and squares in f32 on 16 independent lanes, each block of 1024 values summed
/// into an f64 total ([`lane_blocks`]): vectorised (AVX-512, else AVX2, when the CPU has it,
/// chosen at run time; every kernel gives the portable loop's result bit for bit, since each
/// adds the same terms in the same order) and accurate to about 1e-7 relative, where the
/// screening GEMM's `|q|² + |r|² − 2 q·r` loses everything to cancellation for
/// near-duplicates. A single running f64 sum (one long dependency chain) made re-ranking
/// 800 000-dimensional descriptors the slowest part of an evaluation.
pub(crate) fn exact_sq_distance(q: &[f32], r: &[f32]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        let cpu = dejavu_simd::features();
        if cpu.avx512f {
            // SAFETY: the CPU supports AVX-512F, checked just above.
            return unsafe { sq_distance_avx512(q, r) };
        }
        if cpu.avx2 && cpu.fma {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            return unsafe { sq_distance_avx2(q, r) };
        }
    }
    lane_blocks(q, r, |x, y| (x - y) * (x - y))
}

/// Dot product, summed as [`exact_sq_distance`] is: the screening of a few queries
/// ([`screen_block`] below `SMALL_QUERY_BLOCK` rows), which streams each reference row once.
fn dot(q: &[f32], r: &[f32]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        let cpu = dejavu_simd::features();
        if cpu.avx512f {
            // SAFETY: the CPU supports AVX-512F, checked just above.
            return unsafe { dot_avx512(q, r) };
        }
        if cpu.avx2 && cpu.fma {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            return unsafe { dot_avx2(q, r) };
        }
    }
    lane_blocks(q, r, |x, y| x * y)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn sq_distance_avx512(q: &[f32], r: &[f32]) -> f64 {
    lane_blocks(q, r, |x, y| (x - y) * (x - y))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn dot_avx512(q: &[f32], r: &[f32]) -> f64 {
    lane_blocks(q, r, |x, y| x * y)
}

/// [`exact_sq_distance`] with AVX2 (two 8-lane registers for the 16 lanes; FMA enabled with it,
/// though the separate multiply and add are kept, so the sum is the portable one).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sq_distance_avx2(q: &[f32], r: &[f32]) -> f64 {
    lane_blocks(q, r, |x, y| (x - y) * (x - y))
}

/// [`dot`] with AVX2, as [`sq_distance_avx2`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2(q: &[f32], r: &[f32]) -> f64 {
    lane_blocks(q, r, |x, y| x * y)
}

/// `Σ term(q_i, r_i)`: 16 f32 lanes within blocks of 1024 values, f64 across blocks.
#[inline(always)]
fn lane_blocks(q: &[f32], r: &[f32], term: impl Fn(f32, f32) -> f32) -> f64 {
    const LANES: usize = 16;
    const BLOCK: usize = 64 * LANES;
    let mut total = 0.0f64;
    for (qb, rb) in q.chunks(BLOCK).zip(r.chunks(BLOCK)) {
        let mut acc = [0.0f32; LANES];
        let (qc, rc) = (qb.chunks_exact(LANES), rb.chunks_exact(LANES));
        let tail: f32 = qc.remainder().iter().zip(rc.remainder()).map(|(&a, &b)| term(a, b)).sum();
        for (a, b) in qc.zip(rc) {
            for ((s, &x), &y) in acc.iter_mut().zip(a).zip(b) {
                *s += term(x, y);
            }
        }
        total += acc.iter().map(|&x| f64::from(x)).sum::<f64>() + f64::from(tail);
    }
    total
}

/// For each query, its `k` nearest references among those `allowed(q, r)` accepts, sorted by
/// ascending distance, ties broken by the lower reference index. A query with fewer than `k`
/// allowed references gets all of them. `k == 0` gives empty lists.
///
/// Fails when the dimensions of `queries` and `refs` differ.
pub fn knn<F>(
    queries: MatRef<'_>,
    refs: MatRef<'_>,
    k: usize,
    allowed: F,
) -> Result<Vec<Vec<Neighbour>>, IndexError>
where
    F: Fn(usize, usize) -> bool + Sync,
{
    let r_norms = squared_norms(refs);
    knn_with_norms(queries, refs, &r_norms, k, |_| refs.rows(), allowed)
}

/// Single-run loop-closure search: `descriptors` holds one traversal in order, and query `q` may
/// match only references `r < q − exclude_recent` (strictly earlier, and not among the
/// `exclude_recent` frames just before `q`). Returns the `k` nearest such references per frame
/// (empty for the first `exclude_recent + 1` frames). This is the rule `dejavu eval` and the mapper use.
pub fn knn_single_run(
    descriptors: MatRef<'_>,
    k: usize,
    exclude_recent: usize,
) -> Result<Vec<Vec<Neighbour>>, IndexError> {
    let norms = squared_norms(descriptors);
    knn_with_norms(
        descriptors,
        descriptors,
        &norms,
        k,
        |q| q.saturating_sub(exclude_recent),
        |q, r| r + exclude_recent < q,
    )
}

/// The search proper. `r_norms` are the squared norms of `refs`' rows; `ref_end(q)` is an
/// exclusive upper bound on the reference rows query `q` may match (`allowed` still decides each
/// pair): a query block only visits references below the largest bound of its queries, which
/// halves the work of a single-run search and makes an incremental query touch only the prefix.
pub(crate) fn knn_with_norms<E, F>(
    queries: MatRef<'_>,
    refs: MatRef<'_>,
    r_norms: &[f32],
    k: usize,
    ref_end: E,
    allowed: F,
) -> Result<Vec<Vec<Neighbour>>, IndexError>
where
    E: Fn(usize) -> usize + Sync,
    F: Fn(usize, usize) -> bool + Sync,
{
    if queries.dim != refs.dim {
        return Err(IndexError::DimMismatch { queries: queries.dim, refs: refs.dim });
    }
    if r_norms.len() != refs.rows {
        return Err(IndexError::Shape { len: r_norms.len(), rows: refs.rows, dim: 1 });
    }
    if k == 0 || queries.rows == 0 {
        return Ok(vec![Vec::new(); queries.rows]);
    }
    let keep = k.saturating_add(RERANK_MARGIN);
    let q_norms = squared_norms(queries);
    let n_qblocks = queries.rows.div_ceil(QUERY_BLOCK);
    let blocks: Vec<Vec<Vec<Neighbour>>> = (0..n_qblocks)
        .into_par_iter()
        .map(|qb| {
            let q0 = qb * QUERY_BLOCK;
            let q1 = (q0 + QUERY_BLOCK).min(queries.rows);
            let qblock = queries.slice_rows(q0, q1);
            let qn = q_norms.get(q0..q1).unwrap_or(&[]);
            let r_end = (q0..q1).map(&ref_end).max().unwrap_or(0).min(refs.rows);
            let ref_block = if q1 - q0 <= SMALL_QUERY_BLOCK { SMALL_REF_BLOCK } else { REF_BLOCK };
            let n_rblocks = r_end.div_ceil(ref_block);
            let screened = (0..n_rblocks)
                .into_par_iter()
                .map(|rb| {
                    let r0 = rb * ref_block;
                    let r1 = (r0 + ref_block).min(r_end);
                    screen_block(
                        qblock,
                        q0,
                        qn,
                        refs.slice_rows(r0, r1),
                        r0,
                        r_norms.get(r0..r1).unwrap_or(&[]),
                        keep,
                        &allowed,
                    )
                })
                .reduce(
                    || vec![Vec::new(); q1 - q0],
                    |mut a, b| {
                        for (x, y) in a.iter_mut().zip(b) {
                            merge_top(x, y, keep);
                        }
                        a
                    },
                );
            screened
                .into_iter()
                .enumerate()
                .map(|(i, cands)| rerank(qblock.row(i).unwrap_or(&[]), refs, cands, k))
                .collect::<Vec<_>>()
        })
        .collect();
    Ok(blocks.into_iter().flatten().collect())
}

/// Dot products of one query block with one reference block (one GEMM), turned into screening
/// squared distances; returns each query's best `keep` allowed candidates (distance field holds
/// the squared screening value), sorted.
#[allow(clippy::too_many_arguments)]
fn screen_block<F>(
    qblock: MatRef<'_>,
    q0: usize,
    q_norms: &[f32],
    rblock: MatRef<'_>,
    r0: usize,
    r_norms: &[f32],
    keep: usize,
    allowed: &F,
) -> Vec<Vec<Neighbour>>
where
    F: Fn(usize, usize) -> bool + Sync,
{
    let (m, n, d) = (qblock.rows, rblock.rows, qblock.dim);
    let mut out = vec![Vec::new(); m];
    if m == 0 || n == 0 {
        return out;
    }
    let mut dots = vec![0.0f32; m * n];
    if m <= SMALL_QUERY_BLOCK {
        // A few queries (the mapper's new frames) against many references is memory-bound:
        // read each reference row once, its dot products with the queries come from cache.
        // gemm would first pack the whole reference block, reading it twice.
        for (j, r) in rblock.data.chunks_exact(d).enumerate() {
            for (i, q) in qblock.data.chunks_exact(d).enumerate() {
                if let Some(slot) = dots.get_mut(i * n + j) {
                    *slot = dot(q, r) as f32;
                }
            }
        }
    } else {
        gemm_dots(qblock, rblock, &mut dots);
    }
    for (i, (row, top)) in dots.chunks_exact(n).zip(out.iter_mut()).enumerate() {
        let qi = q0 + i;
        let qn = q_norms.get(i).copied().unwrap_or(0.0);
        for (j, (&dot, &rn)) in row.iter().zip(r_norms).enumerate() {
            let rj = r0 + j;
            if !allowed(qi, rj) {
                continue;
            }
            let mut d2 = qn + rn - 2.0 * dot;
            if d2.is_nan() {
                d2 = f32::INFINITY;
            }
            insert_top(top, Neighbour { index: rj, distance: d2.max(0.0) }, keep);
        }
    }
    out
}

/// Total order on (distance, index).
fn before(a: &Neighbour, b: &Neighbour) -> bool {
    match a.distance.total_cmp(&b.distance) {
        std::cmp::Ordering::Less => true,
        std::cmp::Ordering::Greater => false,
        std::cmp::Ordering::Equal => a.index < b.index,
    }
}

/// `dots = qblock · rblockᵀ` (m×n, row-major) with one GEMM.
pub(crate) fn gemm_dots(qblock: MatRef<'_>, rblock: MatRef<'_>, dots: &mut [f32]) {
    let (m, n, d) = (qblock.rows, rblock.rows, qblock.dim);
    assert!(dots.len() >= m * n, "gemm_dots: output too short");
    // SAFETY: dst is m×n row-major (row stride n, col stride 1) inside `dots` (len m*n);
    // lhs is the query block m×d row-major (stride d, 1) inside qblock.data (len m*d);
    // rhs is the reference block transposed, d×n: element (i, j) = rblock.data[j*d + i], so
    // row stride 1 and col stride d, inside rblock.data (len n*d). The shapes were checked when
    // the MatRefs were built; read_dst = false so dst's initial values are not read.
    unsafe {
        gemm::gemm(
            m,
            n,
            d,
            dots.as_mut_ptr(),
            1,
            n as isize,
            false,
            qblock.data.as_ptr(),
            1,
            d as isize,
            rblock.data.as_ptr(),
            d as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Inserts `c` into the sorted list `top`, keeping at most `keep` entries.
fn insert_top(top: &mut Vec<Neighbour>, c: Neighbour, keep: usize) {
    if top.len() == keep {
        match top.last() {
            Some(last) if before(&c, last) => {
                top.pop();
            }
            _ => return,
        }
    }
    let pos = top.partition_point(|x| before(x, &c));
    top.insert(pos, c);
}

fn merge_top(a: &mut Vec<Neighbour>, b: Vec<Neighbour>, keep: usize) {
    for c in b {
        insert_top(a, c, keep);
    }
}

/// Re-scores the screened candidates exactly and keeps the best `k`.
fn rerank(q: &[f32], refs: MatRef<'_>, cands: Vec<Neighbour>, k: usize) -> Vec<Neighbour> {
    rescore(q, refs, cands.into_iter().map(|c| c.index), k)
}

/// The best `k` of the given reference rows by exact distance to `q`, sorted by (distance, row):
/// the last step of every search here, so that all of them report the same distance for a pair.
pub(crate) fn rescore(
    q: &[f32],
    refs: MatRef<'_>,
    rows: impl Iterator<Item = usize>,
    k: usize,
) -> Vec<Neighbour> {
    let mut exact: Vec<Neighbour> = rows
        .filter_map(|i| {
            Some(Neighbour { index: i, distance: exact_sq_distance(q, refs.row(i)?).sqrt() as f32 })
        })
        .collect();
    exact.sort_by(|a, b| a.distance.total_cmp(&b.distance).then(a.index.cmp(&b.index)));
    exact.truncate(k);
    exact
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random(rows: usize, dim: usize, seed: u64, normalise: bool) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut v: Vec<f32> = (0..rows * dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        if normalise {
            for r in v.chunks_exact_mut(dim) {
                let n = r.iter().map(|x| x * x).sum::<f32>().sqrt();
                r.iter_mut().for_each(|x| *x /= n);
            }
        }
        v
    }

    #[test]
    fn exact_distance_matches_a_plain_f64_sum() {
        for (dim, seed) in [(1, 1), (15, 2), (17, 3), (1024, 4), (100_003, 5), (817_216, 6)] {
            let v = random(2, dim, seed, true);
            let (a, b) = v.split_at(dim);
            let plain: f64 =
                a.iter().zip(b).map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2)).sum();
            let got = exact_sq_distance(a, b);
            assert!((got - plain).abs() <= 1e-6 * plain.max(1e-12), "dim {dim}: {got} vs {plain}");
            assert_eq!(exact_sq_distance(a, a), 0.0);
        }
    }

    /// Every distance and dot kernel this CPU has gives the portable loop's sum bit for bit, for
    /// lengths around the 16 lanes and the 1024-value blocks.
    #[test]
    fn the_distance_kernels_agree_with_the_portable_sum() {
        for (i, dim) in
            [0, 1, 7, 8, 15, 16, 17, 1023, 1024, 1025, 3000, 50_176].into_iter().enumerate()
        {
            let v = random(2, dim, 40 + i as u64, false);
            let (a, b) = v.split_at(dim);
            let sq = lane_blocks(a, b, |x, y| (x - y) * (x - y));
            let dp = lane_blocks(a, b, |x, y| x * y);
            let mut kernels: Vec<(&str, f64, f64)> =
                vec![("dispatched", exact_sq_distance(a, b), dot(a, b))];
            #[cfg(target_arch = "x86_64")]
            {
                let cpu = dejavu_simd::features();
                if cpu.avx2 && cpu.fma {
                    // SAFETY: the CPU supports AVX2 and FMA, checked just above.
                    kernels.push(("avx2", unsafe { sq_distance_avx2(a, b) }, unsafe {
                        dot_avx2(a, b)
                    }));
                }
                if cpu.avx512f {
                    // SAFETY: the CPU supports AVX-512F, checked just above.
                    kernels.push(("avx512", unsafe { sq_distance_avx512(a, b) }, unsafe {
                        dot_avx512(a, b)
                    }));
                }
            }
            for (name, got_sq, got_dot) in kernels {
                assert_eq!(got_sq.to_bits(), sq.to_bits(), "{name} distance, dim {dim}");
                assert_eq!(got_dot.to_bits(), dp.to_bits(), "{name} dot, dim {dim}");
            }
        }
    }

    /// The reference: every pair, exact distance, full sort.
    fn brute(
        q: &[f32],
        r: &[f32],
        dim: usize,
        k: usize,
        allowed: impl Fn(usize, usize) -> bool,
    ) -> Vec<Vec<Neighbour>> {
        q.chunks_exact(dim)
            .enumerate()
            .map(|(qi, qv)| {
                let mut all: Vec<Neighbour> = r
                    .chunks_exact(dim)
                    .enumerate()
                    .filter(|(ri, _)| allowed(qi, *ri))
                    .map(|(ri, rv)| Neighbour {
                        index: ri,
                        distance: exact_sq_distance(qv, rv).sqrt() as f32,
                    })
                    .collect();
                all.sort_by(|a, b| a.distance.total_cmp(&b.distance).then(a.index.cmp(&b.index)));
                all.truncate(k);
                all
            })
            .collect()
    }

    fn assert_same(got: &[Vec<Neighbour>], want: &[Vec<Neighbour>]) {
        assert_eq!(got.len(), want.len());
        for (qi, (g, w)) in got.iter().zip(want).enumerate() {
            assert_eq!(g.len(), w.len(), "query {qi}");
            for (a, b) in g.iter().zip(w) {
                assert_eq!(a.index, b.index, "query {qi}: {g:?} vs {w:?}");
                assert!((a.distance - b.distance).abs() <= 1e-6, "query {qi}: {a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn matches_brute_force_unnormalised_across_blocks() {
        // More queries and refs than one block in each direction, dim not a multiple of 8.
        let (nq, nr, dim) = (QUERY_BLOCK + 37, REF_BLOCK * 2 + 5, 19);
        let q = random(nq, dim, 1, false);
        let r = random(nr, dim, 2, false);
        let got = knn(
            MatRef::new(&q, nq, dim).expect("valid test input"),
            MatRef::new(&r, nr, dim).expect("valid test input"),
            5,
            |_, _| true,
        )
        .expect("valid test input");
        assert_same(&got, &brute(&q, &r, dim, 5, |_, _| true));
    }

    #[test]
    fn few_queries_stream_dot_products_and_match_brute_force() {
        // 1..=SMALL_QUERY_BLOCK queries take the streaming path, across reference blocks.
        for (nq, seed) in [(1, 21), (3, 22), (SMALL_QUERY_BLOCK, 23)] {
            let (nr, dim) = (SMALL_REF_BLOCK * 5 + 3, 37);
            let q = random(nq, dim, seed, true);
            let r = random(nr, dim, seed + 100, true);
            let allowed = |q: usize, r: usize| (q + r) % 4 != 1;
            let got = knn(
                MatRef::new(&q, nq, dim).expect("valid"),
                MatRef::new(&r, nr, dim).expect("valid"),
                4,
                allowed,
            )
            .expect("knn");
            assert_same(&got, &brute(&q, &r, dim, 4, allowed));
        }
    }

    #[test]
    fn matches_brute_force_normalised_with_filter() {
        let (nq, nr, dim) = (50, 700, 64);
        let q = random(nq, dim, 3, true);
        let r = random(nr, dim, 4, true);
        let allowed = |q: usize, r: usize| !(q + r).is_multiple_of(3);
        let got = knn(
            MatRef::new(&q, nq, dim).expect("valid test input"),
            MatRef::new(&r, nr, dim).expect("valid test input"),
            3,
            allowed,
        )
        .expect("valid test input");
        assert_same(&got, &brute(&q, &r, dim, 3, allowed));
    }

    #[test]
    fn single_run_rule() {
        let (n, dim, w) = (300, 16, 10);
        let d = random(n, dim, 5, true);
        let got = knn_single_run(MatRef::new(&d, n, dim).expect("valid test input"), 2, w)
            .expect("valid test input");
        let want = brute(&d, &d, dim, 2, |q, r| r + w < q);
        assert_same(&got, &want);
        assert!(got[..=w].iter().all(Vec::is_empty));
        assert_eq!(got[w + 1].len(), 1);
        assert_eq!(got[w + 1][0].index, 0);
        for (qi, list) in got.iter().enumerate() {
            assert!(list.iter().all(|nb| nb.index + w < qi));
        }
    }

    #[test]
    fn ties_break_by_lower_index_and_self_is_zero() {
        let dim = 4;
        // rows 1 and 3 identical: equal distances to any query.
        let r = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0];
        let q = [0.0, 1.0, 0.0, 0.0];
        let got = knn(
            MatRef::new(&q, 1, dim).expect("valid test input"),
            MatRef::new(&r, 4, dim).expect("valid test input"),
            4,
            |_, _| true,
        )
        .expect("valid test input");
        let idx: Vec<usize> = got[0].iter().map(|n| n.index).collect();
        assert_eq!(idx, vec![1, 3, 0, 2]);
        assert_eq!(got[0][0].distance, 0.0);
        assert!((got[0][2].distance - 2f32.sqrt()).abs() < 1e-6);
    }

    #[test]
    fn k_larger_than_refs_and_k_zero() {
        let dim = 3;
        let r = random(4, dim, 6, false);
        let q = random(2, dim, 7, false);
        let (qm, rm) = (
            MatRef::new(&q, 2, dim).expect("valid test input"),
            MatRef::new(&r, 4, dim).expect("valid test input"),
        );
        let got = knn(qm, rm, 10, |_, _| true).expect("valid test input");
        assert!(got.iter().all(|l| l.len() == 4));
        assert!(knn(qm, rm, 0, |_, _| true).expect("valid test input").iter().all(Vec::is_empty));
        let empty = MatRef::new(&[], 0, dim).expect("valid test input");
        assert!(
            knn(qm, empty, 3, |_, _| true).expect("valid test input").iter().all(Vec::is_empty)
        );
    }

    #[test]
    fn bad_input_is_an_error() {
        let mut v = vec![0.5f32; 12];
        v[7] = f32::NAN;
        match MatRef::new(&v, 3, 4) {
            Err(IndexError::NonFinite { row: 1, col: 3, .. }) => {}
            other => panic!("expected NonFinite at (1, 3), got {other:?}"),
        }
        v[7] = f32::INFINITY;
        assert!(matches!(MatRef::new(&v, 3, 4), Err(IndexError::NonFinite { .. })));
        assert!(matches!(MatRef::new(&[0.0; 5], 2, 3), Err(IndexError::Shape { .. })));
        assert!(matches!(MatRef::new(&[], 0, 0), Err(IndexError::ZeroDim)));
        let a = [0.0f32; 6];
        let (q, r) = (
            MatRef::new(&a, 2, 3).expect("valid test input"),
            MatRef::new(&a, 3, 2).expect("valid test input"),
        );
        assert!(matches!(
            knn(q, r, 1, |_, _| true),
            Err(IndexError::DimMismatch { queries: 3, refs: 2 })
        ));
    }
}
