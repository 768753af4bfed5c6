//! Exact search over an 8-bit copy of the map: the map's queries read one byte per value instead
//! of four, and re-score exactly only the rows the bound cannot rule out.
//!
//! Algorithm and bound: `docs/algorithms/search.md`, "Bounded 8-bit screen". In short: each row
//! `x` is stored as codes `u ∈ 0..=255` with `x̃ = offset + scale·u` and its exact residual norm
//! `ε = ||x − x̃||`. For a query `q`, `q·x̃` is cheap and `|q·x − q·x̃| <= ||q||·ε` (Cauchy–Schwarz),
//! so each row's squared distance lies in a known interval. The `k`-th smallest upper end bounds
//! the answer; only rows whose lower end is below it can be among the `k` nearest, and those are
//! re-scored exactly by the same function as every other search ([`crate::search`]). The result is
//! therefore the exact k-NN, with distances bit-identical to [`crate::knn`]'s.

use rayon::prelude::*;

use crate::search::{rescore, MatRef, Neighbour};

/// Queries screened together: each 8-bit row comes from memory once per group (the other
/// queries of the group read it again from cache).
const GROUP: usize = 8;
/// Rows per parallel task.
const ROWS_PER_TASK: usize = 32;
/// Relative slack added to the bounds: covers the f32 rounding of the screening dot products
/// (at most 64 terms per f32 lane within a block: below 4e-6 relative) and of the stored norms.
const SLACK: f64 = 1e-5;

/// The 8-bit copy of one row.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RowCode {
    /// `x̃_i = offset + scale · u_i`.
    scale: f32,
    offset: f32,
    /// `||x − x̃||`, rounded up.
    err: f64,
    /// `||u||` (bounds the rounding of `Σ q_i u_i`).
    code_norm: f64,
    /// `Σ u_i` (exact: an integer below 2^53).
    code_sum: f64,
}

/// The 8-bit copies of a map's rows, in row order.
#[derive(Debug, Clone, Default)]
pub(crate) struct Codes {
    codes: Vec<u8>,
    rows: Vec<RowCode>,
}

impl Codes {
    pub(crate) fn reserve(&mut self, rows: usize, dim: usize) {
        self.rows.reserve(rows);
        self.codes.reserve(rows.saturating_mul(dim));
    }

    /// Bytes held by the codes.
    pub(crate) fn bytes(&self) -> usize {
        self.codes.len() + self.rows.len() * std::mem::size_of::<RowCode>()
    }

    /// Appends the code of row `x` (finite values).
    pub(crate) fn push(&mut self, x: &[f32]) {
        let (lo, hi) = x.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
        let (lo, hi) = if lo <= hi { (lo, hi) } else { (0.0, 0.0) };
        let scale = (hi - lo) / 255.0;
        let start = self.codes.len();
        if scale > 0.0 && scale.is_finite() {
            let inv = 1.0 / scale;
            // Round half up by truncation (the values are >= 0; `f32::round` is a libm call).
            self.codes.extend(x.iter().map(|&v| ((v - lo) * inv + 0.5).clamp(0.0, 255.0) as u8));
        } else {
            self.codes.resize(start + x.len(), 0);
        }
        let (scale, offset) = if scale.is_finite() { (scale, lo) } else { (0.0, lo) };
        // x̃ in f64 is exact (an f32 times an 8-bit integer plus an f32), so ε is accurate to f64 rounding.
        let (mut err2, mut code2, mut sum) = (0.0f64, 0.0f64, 0.0f64);
        for (&v, &u) in x.iter().zip(self.codes.get(start..).unwrap_or(&[])) {
            let r = f64::from(v) - (f64::from(offset) + f64::from(scale) * f64::from(u));
            err2 += r * r;
            code2 += f64::from(u) * f64::from(u);
            sum += f64::from(u);
        }
        self.rows.push(RowCode { scale, offset, err: err2.sqrt() * (1.0 + 1e-9), code_norm: code2.sqrt(), code_sum: sum });
    }
}

/// One query of a screened search.
pub(crate) struct Query<'a> {
    /// The descriptor (finite, the map's dim).
    pub(crate) values: &'a [f32],
    /// Rows `0..end` may match (`allowed` still decides each).
    pub(crate) end: usize,
}

/// For each query, its `k` nearest rows among those `allowed(query, row)` accepts, by exact
/// Euclidean distance, sorted by (distance, row); only rows at squared distance `<= max_d2`
/// need be returned (pass `f64::INFINITY` for all). Same contract as [`crate::knn`] over the
/// rows of `data` (`norms` = their squared norms, `codes` = their 8-bit copies).
pub(crate) fn knn_screened<F>(
    queries: &[Query<'_>],
    data: MatRef<'_>,
    norms: &[f32],
    codes: &Codes,
    k: usize,
    max_d2: f64,
    allowed: F,
) -> Vec<Vec<Neighbour>>
where
    F: Fn(usize, usize) -> bool + Sync,
{
    knn_screened_as(integer_screen_available(), queries, data, norms, codes, k, max_d2, allowed)
}

/// [`knn_screened`] with the screen chosen: `integer` or f32 queries (the tests run both).
#[allow(clippy::too_many_arguments)]
fn knn_screened_as<F>(integer: bool, queries: &[Query<'_>], data: MatRef<'_>, norms: &[f32], codes: &Codes, k: usize, max_d2: f64, allowed: F) -> Vec<Vec<Neighbour>>
where
    F: Fn(usize, usize) -> bool + Sync,
{
    let mut out = Vec::with_capacity(queries.len());
    for (g, group) in queries.chunks(GROUP).enumerate() {
        let q0 = g * GROUP;
        let bounds = screen_group(group, q0, data.dim(), norms, codes, integer, &allowed);
        for (i, (q, b)) in group.iter().zip(bounds).enumerate() {
            out.push(select_and_rescore(q.values, data, b, k, max_d2, |r| allowed(q0 + i, r)));
        }
    }
    out
}

/// Squared-distance interval of one (query, row) pair.
#[derive(Clone, Copy)]
struct Bound {
    row: usize,
    lo: f64,
    hi: f64,
}

/// Whether this CPU runs the integer screen (AVX-512 VNNI: 64 byte products per instruction).
fn integer_screen_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512bw") && std::arch::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A query quantised for the integer screen: `q̂_i = lo + step·v_i`, `v_i ∈ 0..=255`, stored as
/// `w_i = v_i − 128` (the signed operand of the byte dot product).
struct QuantQuery {
    w: Vec<i8>,
    lo: f64,
    step: f64,
    /// `Σ v_i` (exact).
    v_sum: f64,
    /// `||q − q̂||`, rounded up.
    delta: f64,
}

impl QuantQuery {
    fn new(q: &[f32]) -> Self {
        let (lo, hi) = q.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
        let (lo, hi) = if lo <= hi { (f64::from(lo), f64::from(hi)) } else { (0.0, 0.0) };
        let step = (hi - lo) / 255.0;
        let step = if step > 0.0 && step.is_finite() { step } else { 0.0 };
        // The codes may round any way (f32 here, vectorised): `delta` below measures, in f64,
        // what q̂ = lo + step·v misses of q, and only `delta` enters the bound.
        let (lo32, inv32) = (lo as f32, if step > 0.0 { (1.0 / step) as f32 } else { 0.0 });
        // Round half up by truncation of a value >= 0 (`f32::round` is a libm call).
        let v: Vec<u8> = q.iter().map(|&x| ((x - lo32) * inv32 + 0.5).clamp(0.0, 255.0) as u8).collect();
        let (mut d2, mut v_sum) = ([0.0f64; 8], [0u64; 8]);
        for (qc, vc) in q.chunks(8).zip(v.chunks(8)) {
            for (l, (&x, &c)) in qc.iter().zip(vc).enumerate() {
                let r = f64::from(x) - (lo + step * f64::from(c));
                if let (Some(d), Some(s)) = (d2.get_mut(l), v_sum.get_mut(l)) {
                    *d += r * r;
                    *s += u64::from(c);
                }
            }
        }
        let w = v.iter().map(|&c| (i16::from(c) - 128) as i8).collect();
        Self { w, lo, step, v_sum: v_sum.iter().sum::<u64>() as f64, delta: d2.iter().sum::<f64>().sqrt() * (1.0 + 1e-9) }
    }

    /// `q̂·x̃` for a row (its `Σ u` in `code`) from `wu = Σ w_i u_i`, and a bound on its f64
    /// rounding.
    fn dot(&self, code: &RowCode, wu: i64, dim: usize) -> (f64, f64) {
        // Σ v_i u_i = Σ w_i u_i + 128 Σ u_i, exact in integers.
        let vu = wu as f64 + 128.0 * code.code_sum;
        let (scale, offset) = (f64::from(code.scale), f64::from(code.offset));
        let terms = [dim as f64 * self.lo * offset, self.lo * scale * code.code_sum, self.step * offset * self.v_sum, self.step * scale * vu];
        let rounding = 1e-12 * terms.iter().map(|t| t.abs()).sum::<f64>();
        (terms.iter().sum(), rounding)
    }
}

/// Screens a group of queries against every row below their `end`s: one pass over the codes.
/// `integer`: quantise the queries too and use the integer dot product (only where
/// [`integer_screen_available`]; else the scalar fallback is slow); otherwise the queries stay f32.
fn screen_group<F>(group: &[Query<'_>], q0: usize, dim: usize, norms: &[f32], codes: &Codes, integer: bool, allowed: &F) -> Vec<Vec<Bound>>
where
    F: Fn(usize, usize) -> bool + Sync,
{
    let stats: Vec<(f64, f64, f64)> = group
        .iter()
        .map(|q| {
            let (sum, sq) = q.values.iter().fold((0.0f64, 0.0f64), |(s, n), &v| (s + f64::from(v), n + f64::from(v) * f64::from(v)));
            (sum, sq.sqrt(), sq)
        })
        .collect();
    let quant: Vec<QuantQuery> = if integer { group.iter().map(|q| QuantQuery::new(q.values)).collect() } else { Vec::new() };
    let end = group.iter().map(|q| q.end).max().unwrap_or(0).min(codes.rows.len()).min(norms.len());
    let sqrt_dim = (dim as f64).sqrt();
    let tasks = end.div_ceil(ROWS_PER_TASK);
    let per_task: Vec<Vec<Vec<Bound>>> = (0..tasks)
        .into_par_iter()
        .map(|t| {
            let (r0, r1) = (t * ROWS_PER_TASK, ((t + 1) * ROWS_PER_TASK).min(end));
            let mut found = vec![Vec::new(); group.len()];
            let wanted: Vec<[bool; GROUP]> =
                (r0..r1).map(|r| std::array::from_fn(|i| group.get(i).is_some_and(|q| r < q.end && allowed(q0 + i, r)))).collect();
            let sums = if quant.is_empty() { Vec::new() } else { tiled_idots(&quant, codes, dim, r0, &wanted) };
            for (t_row, r) in (r0..r1).enumerate() {
                let (Some(code), Some(row_codes), Some(&xn2), Some(want)) =
                    (codes.rows.get(r), codes.codes.get(r * dim..(r + 1) * dim), norms.get(r), wanted.get(t_row))
                else {
                    continue;
                };
                let (scale, offset) = (f64::from(code.scale), f64::from(code.offset));
                let xn2 = f64::from(xn2);
                for (i, (list, q)) in found.iter_mut().zip(group).enumerate() {
                    let (Some(&(qsum, qnorm, qn2)), Some(&true)) = (stats.get(i), want.get(i)) else { continue };
                    // `approx` ≈ q·x with |q·x − approx| <= err (docs/algorithms/search.md).
                    let (approx, err) = match quant.get(i) {
                        Some(qq) => {
                            // q·x = q̂·x̃ + (q − q̂)·x̃ + q·(x − x̃), and ||x̃|| <= ||x|| + ε.
                            let wu = sums.get(t_row).and_then(|s: &[i64; GROUP]| s.get(i)).copied().unwrap_or(0);
                            let (d, rounding) = qq.dot(code, wu, dim);
                            (d, qnorm * code.err + qq.delta * (xn2.sqrt() * (1.0 + SLACK) + code.err) + rounding)
                        }
                        None => {
                            let s = code_dot(q.values, row_codes);
                            (scale * s + offset * qsum, qnorm * code.err + SLACK * qnorm * (scale * code.code_norm + offset.abs() * sqrt_dim))
                        }
                    };
                    let centre = qn2 + xn2 - 2.0 * approx;
                    let pad = 2.0 * err + SLACK * (qn2 + xn2);
                    list.push(Bound { row: r, lo: centre - pad, hi: centre + pad });
                }
            }
            found
        })
        .collect();
    let mut bounds = vec![Vec::with_capacity(end); group.len()];
    for task in per_task {
        for (all, part) in bounds.iter_mut().zip(task) {
            all.extend(part);
        }
    }
    bounds
}

/// Bytes of each row (and of each query) per tile of [`tiled_idots`]: the group's query tiles
/// (8 × 4 KiB) stay in L1 while the rows' tiles stream past them.
const TILE: usize = 4096;

/// `Σ w_i u_i` for every wanted (row, query) pair of rows `r0..r0 + wanted.len()`, tile by tile
/// over the dims: each query tile is read from L1 for every row instead of from L2 (a whole
/// 50176-d query is 49 KiB), so a group costs about one pass over the rows' codes.
fn tiled_idots(quant: &[QuantQuery], codes: &Codes, dim: usize, r0: usize, wanted: &[[bool; GROUP]]) -> Vec<[i64; GROUP]> {
    let mut sums = vec![[0i64; GROUP]; wanted.len()];
    for c0 in (0..dim).step_by(TILE) {
        let c1 = (c0 + TILE).min(dim);
        for ((r, want), sum) in (r0..).zip(wanted).zip(sums.iter_mut()) {
            let Some(u) = codes.codes.get(r * dim + c0..r * dim + c1) else { continue };
            for ((qq, &w), s) in quant.iter().zip(want).zip(sum.iter_mut()) {
                if w && let Some(wt) = qq.w.get(c0..c1) {
                    *s += code_idot(wt, u);
                }
            }
        }
    }
    sums
}

/// `Σ w[l] · u[l]` over the common length, exact.
fn code_idot(w: &[i8], u: &[u8]) -> i64 {
    #[cfg(target_arch = "x86_64")]
    if integer_screen_available() {
        // SAFETY: the CPU supports AVX-512F, BW and VNNI, checked just above.
        return unsafe { code_idot_vnni(w, u) };
    }
    w.iter().zip(u).map(|(&a, &b)| i64::from(a) * i64::from(b)).sum()
}

/// Bytes per block of [`code_idot_vnni`] before its i32 lanes are summed into i64: a lane gains
/// at most 4·255·128 per instruction and sees block/64 of them across the four accumulators.
const IDOT_BLOCK: usize = 65536;

/// [`code_idot`] with AVX-512 VNNI: `vpdpbusd` multiplies 64 code bytes by 64 signed query
/// bytes and adds each group of four products into an i32 lane; four independent accumulators.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn code_idot_vnni(w: &[i8], u: &[u8]) -> i64 {
    use std::arch::x86_64::*;
    let n = w.len().min(u.len());
    let (wp, up) = (w.as_ptr(), u.as_ptr());
    let mut total = 0i64;
    let mut start = 0;
    while start < n {
        let end = (start + IDOT_BLOCK).min(n);
        let mut acc = [_mm512_setzero_si512(); 4];
        let mut l = start;
        while l + 256 <= end {
            for (j, a) in acc.iter_mut().enumerate() {
                let off = l + 64 * j;
                // The codes stream from memory: ask for them well ahead (a hint: no fault past the end).
                _mm_prefetch::<_MM_HINT_T0>(up.wrapping_add(off + PREFETCH).cast());
                // SAFETY: off + 64 <= l + 256 <= end <= n, the length of both slices (unaligned loads).
                let (c, x) = unsafe { (_mm512_loadu_si512(up.add(off).cast()), _mm512_loadu_si512(wp.add(off).cast())) };
                *a = _mm512_dpbusd_epi32(*a, c, x);
            }
            l += 256;
        }
        while l + 64 <= end {
            // SAFETY: l + 64 <= end <= n, as above.
            let (c, x) = unsafe { (_mm512_loadu_si512(up.add(l).cast()), _mm512_loadu_si512(wp.add(l).cast())) };
            acc[0] = _mm512_dpbusd_epi32(acc[0], c, x);
            l += 64;
        }
        let sum = _mm512_add_epi32(_mm512_add_epi32(acc[0], acc[1]), _mm512_add_epi32(acc[2], acc[3]));
        let wide = _mm512_add_epi64(_mm512_cvtepi32_epi64(_mm512_castsi512_si256(sum)), _mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64::<1>(sum)));
        total += _mm512_reduce_add_epi64(wide);
        // The tail of the last block (fewer than 64 values).
        total += w.get(l..end).unwrap_or(&[]).iter().zip(u.get(l..end).unwrap_or(&[])).map(|(&a, &b)| i64::from(a) * i64::from(b)).sum::<i64>();
        start = end;
    }
    total
}

/// `Σ q[l] · u[l]` over the common length, summed in f32 within blocks of [`DOT_BLOCK`] values
/// and in f64 across blocks.
fn code_dot(q: &[f32], u: &[u8]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU supports AVX-512F, checked just above.
        return unsafe { code_dot_avx512(q, u) };
    }
    q.chunks(DOT_BLOCK)
        .zip(u.chunks(DOT_BLOCK))
        .map(|(qb, ub)| {
            let mut acc = [0.0f32; 16];
            for (i, (&x, &c)) in qb.iter().zip(ub).enumerate() {
                if let Some(a) = acc.get_mut(i % 16) {
                    *a += x * f32::from(c);
                }
            }
            acc.iter().map(|&a| f64::from(a)).sum::<f64>()
        })
        .sum()
}

/// How far ahead of the codes being read the next ones are requested (bytes).
const PREFETCH: usize = 2048;

/// Values summed in f32 before the running total goes to f64.
const DOT_BLOCK: usize = 1024;

/// [`code_dot`] with AVX-512: 16 codes widened to f32 per step, four independent FMA
/// accumulators (an f32 array accumulator would live on the stack and serialise the adds).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn code_dot_avx512(q: &[f32], u: &[u8]) -> f64 {
    use std::arch::x86_64::*;
    let n = q.len().min(u.len());
    let (qp, up) = (q.as_ptr(), u.as_ptr());
    let mut total = 0.0f64;
    let mut start = 0;
    while start < n {
        let end = (start + DOT_BLOCK).min(n);
        let mut acc = [_mm512_setzero_ps(); 4];
        let mut l = start;
        while l + 64 <= end {
            // The codes stream from memory: ask for them well ahead (a hint: no fault past the end).
            _mm_prefetch::<_MM_HINT_T0>(up.wrapping_add(l + PREFETCH).cast());
            for (j, a) in acc.iter_mut().enumerate() {
                let off = l + 16 * j;
                // SAFETY: off + 16 <= l + 64 <= end <= n, the length of both slices: the 16
                // codes and 16 query values read are in bounds (unaligned loads).
                let (c, x) = unsafe { (_mm_loadu_si128(up.add(off).cast()), _mm512_loadu_ps(qp.add(off))) };
                *a = _mm512_fmadd_ps(x, _mm512_cvtepi32_ps(_mm512_cvtepu8_epi32(c)), *a);
            }
            l += 64;
        }
        // Then 16 at a time (dims that are not a multiple of 64).
        while l + 16 <= end {
            // SAFETY: l + 16 <= end <= n, as above.
            let (c, x) = unsafe { (_mm_loadu_si128(up.add(l).cast()), _mm512_loadu_ps(qp.add(l))) };
            acc[0] = _mm512_fmadd_ps(x, _mm512_cvtepi32_ps(_mm512_cvtepu8_epi32(c)), acc[0]);
            l += 16;
        }
        let sum = _mm512_add_ps(_mm512_add_ps(acc[0], acc[1]), _mm512_add_ps(acc[2], acc[3]));
        total += f64::from(_mm512_reduce_add_ps(sum));
        // The tail of the last block (fewer than 16 values).
        total += q.get(l..end).unwrap_or(&[]).iter().zip(u.get(l..end).unwrap_or(&[])).map(|(&x, &c)| f64::from(x) * f64::from(c)).sum::<f64>();
        start = end;
    }
    total
}

/// From the intervals of one query: the `k`-th smallest upper end `u_k`; every row whose lower
/// end is `<= min(u_k, max_d2)` is re-scored exactly; the best `k` are returned.
fn select_and_rescore(
    q: &[f32],
    data: MatRef<'_>,
    mut bounds: Vec<Bound>,
    k: usize,
    max_d2: f64,
    allowed: impl Fn(usize) -> bool,
) -> Vec<Neighbour> {
    if k == 0 || bounds.is_empty() {
        return Vec::new();
    }
    let cut = if bounds.len() > k {
        let (_, kth, _) = bounds.select_nth_unstable_by(k - 1, |a, b| a.hi.total_cmp(&b.hi));
        kth.hi
    } else {
        bounds.iter().map(|b| b.hi).fold(f64::NEG_INFINITY, f64::max)
    };
    // The reported distance is an f32 sqrt of an f64 sum: rows within its rounding of the cut
    // must be re-scored too, or a tie at the k-th place could go the other way than in `knn`.
    let cut = cut.min(max_d2) * (1.0 + SLACK) + f64::MIN_POSITIVE;
    rescore(q, data, bounds.iter().filter(|b| b.lo <= cut && allowed(b.row)).map(|b| b.row), k)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{knn, MatRef};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn rows(n: usize, dim: usize, seed: u64, relu: bool) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Near-duplicates of a few prototypes, like frames of one place, so that many rows fall
        // within the bound of each other and the selection is exercised.
        let protos: Vec<Vec<f32>> = (0..4).map(|_| (0..dim).map(|_| rng.random_range(-1.0f32..1.0)).collect()).collect();
        let mut v = Vec::with_capacity(n * dim);
        for i in 0..n {
            let p = &protos[i % protos.len()];
            let mut r: Vec<f32> = p.iter().map(|&x| x + rng.random_range(-0.05f32..0.05)).collect();
            if relu {
                r.iter_mut().for_each(|x| *x = x.max(0.0));
            }
            let norm = r.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            r.iter_mut().for_each(|x| *x /= norm);
            v.extend(r);
        }
        v
    }

    /// The screens this CPU can run: f32 queries always, integer where AVX-512 VNNI is present.
    fn modes() -> Vec<bool> {
        if integer_screen_available() { vec![false, true] } else { vec![false] }
    }

    fn screened(integer: bool, data: &[f32], dim: usize, queries: &[Vec<f32>], ends: &[usize], k: usize, allowed: impl Fn(usize, usize) -> bool + Sync) -> Vec<Vec<Neighbour>> {
        let m = MatRef::from_rows(data, dim).expect("valid");
        let norms = crate::search::squared_norms(m);
        let mut codes = Codes::default();
        for r in data.chunks_exact(dim) {
            codes.push(r);
        }
        let qs: Vec<Query<'_>> = queries.iter().zip(ends).map(|(q, &end)| Query { values: q, end }).collect();
        knn_screened_as(integer, &qs, m, &norms, &codes, k, f64::INFINITY, allowed)
    }

    #[test]
    fn equals_the_gemm_search_exactly() {
        // 9000: several tiles of the integer screen, the last one partial.
        for (relu, dim, seed) in [(true, 1000, 1), (false, 333, 2), (true, 2049, 3), (true, 9000, 4)] {
            let n = 300;
            let data = rows(n, dim, seed, relu);
            let queries: Vec<Vec<f32>> = rows(GROUP + 3, dim, seed + 50, relu).chunks_exact(dim).map(<[f32]>::to_vec).collect();
            let ends: Vec<usize> = (0..queries.len()).map(|i| n - 20 * i).collect();
            let allowed = |q: usize, r: usize| r < n - 20 * q && (q + r) % 5 != 2;
            for k in [1, 3, 10] {
                let flat: Vec<f32> = queries.concat();
                let want = knn(MatRef::from_rows(&flat, dim).expect("q"), MatRef::from_rows(&data, dim).expect("r"), k, allowed).expect("knn");
                for integer in modes() {
                    let got = screened(integer, &data, dim, &queries, &ends, k, allowed);
                    // Same rows, same distances, bit for bit (the same exact re-scoring).
                    assert_eq!(got, want, "relu {relu}, dim {dim}, k {k}, integer screen {integer}");
                }
            }
        }
    }

    #[test]
    fn the_integer_dot_is_exact_at_every_length_and_extreme() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for n in [0usize, 1, 63, 64, 65, 255, 256, 257, 1000, 65536, 65600, 131_078] {
            let w: Vec<i8> = (0..n).map(|_| rng.random_range(i8::MIN..=i8::MAX)).collect();
            let u: Vec<u8> = (0..n).map(|_| rng.random_range(0..=u8::MAX)).collect();
            let want: i64 = w.iter().zip(&u).map(|(&a, &b)| i64::from(a) * i64::from(b)).sum();
            assert_eq!(code_idot(&w, &u), want, "n {n}");
            // The largest products everywhere: no i32 lane overflows.
            let (w, u) = (vec![i8::MIN; n], vec![u8::MAX; n]);
            assert_eq!(code_idot(&w, &u), -128 * 255 * n as i64, "n {n}, extreme");
        }
    }

    #[test]
    fn the_bound_holds_for_every_row() {
        // 9000: several tiles of the integer screen, the last one partial.
        for dim in [777, 9000] {
            let data = rows(64, dim, 7, false);
            let q: Vec<f32> = rows(1, dim, 8, false);
            let m = MatRef::from_rows(&data, dim).expect("valid");
            let norms = crate::search::squared_norms(m);
            let mut codes = Codes::default();
            data.chunks_exact(dim).for_each(|r| codes.push(r));
            let group = [Query { values: &q, end: 64 }];
            for integer in modes() {
                let bounds = screen_group(&group, 0, dim, &norms, &codes, integer, &|_, _| true);
                assert_eq!(bounds[0].len(), 64);
                for b in &bounds[0] {
                    let d2 = crate::search::exact_sq_distance(&q, &data[b.row * dim..(b.row + 1) * dim]);
                    assert!(b.lo <= d2 && d2 <= b.hi, "dim {dim}, integer {integer}, row {}: {} not in [{}, {}]", b.row, d2, b.lo, b.hi);
                    assert!(b.hi - b.lo < 0.2, "dim {dim}, integer {integer}: bound too loose to be useful: {}", b.hi - b.lo);
                }
            }
        }
    }

    #[test]
    fn constant_and_zero_rows_are_coded_exactly() {
        let dim = 10;
        let data: Vec<f32> = [vec![0.0f32; dim], vec![0.3f32; dim], (0..dim).map(|i| i as f32).collect()].concat();
        let mut codes = Codes::default();
        data.chunks_exact(dim).for_each(|r| codes.push(r));
        assert_eq!(codes.rows[0].err, 0.0);
        assert_eq!(codes.rows[1].err, 0.0);
        assert!(codes.rows[2].err < 0.02 * (dim as f64).sqrt());
        let q = vec![vec![0.3f32; dim]];
        for integer in modes() {
            let got = screened(integer, &data, dim, &q, &[3], 2, |_, _| true);
            assert_eq!(got[0][0], Neighbour { index: 1, distance: 0.0 });
            assert_eq!(got[0][1].index, 0);
        }
    }

    #[test]
    fn max_d2_limits_what_is_returned_but_never_the_nearest_under_it() {
        let dim = 64;
        let data = rows(100, dim, 9, true);
        let q: Vec<Vec<f32>> = vec![data[5 * dim..6 * dim].iter().map(|x| x + 0.001).collect()];
        let m = MatRef::from_rows(&data, dim).expect("valid");
        let norms = crate::search::squared_norms(m);
        let mut codes = Codes::default();
        data.chunks_exact(dim).for_each(|r| codes.push(r));
        let qs = [Query { values: &q[0], end: 100 }];
        for integer in modes() {
            let all = knn_screened_as(integer, &qs, m, &norms, &codes, 1, f64::INFINITY, |_, _| true);
            let near = knn_screened_as(integer, &qs, m, &norms, &codes, 1, 0.01, |_, _| true);
            assert_eq!(all, near);
            assert_eq!(all[0][0].index, 5);
            // Below the nearest distance: nothing needs to be returned, and whatever is returned
            // is still the nearest, never another row.
            let none = knn_screened_as(integer, &qs, m, &norms, &codes, 1, 1e-9, |_, _| true);
            assert!(none[0].is_empty() || none[0] == all[0], "{none:?}");
        }
    }
}
