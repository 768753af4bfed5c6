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

use crate::search::{MatRef, Neighbour, rescore};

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
        let (lo, hi) =
            x.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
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
        for (&v, &u) in x.iter().zip(&self.codes[start..]) {
            let r = f64::from(v) - (f64::from(offset) + f64::from(scale) * f64::from(u));
            err2 += r * r;
            code2 += f64::from(u) * f64::from(u);
            sum += f64::from(u);
        }
        self.rows.push(RowCode {
            scale,
            offset,
            err: err2.sqrt() * (1.0 + 1e-9),
            code_norm: code2.sqrt(),
            code_sum: sum,
        });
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
fn knn_screened_as<F>(
    integer: bool,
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
        let cpu = dejavu_simd::features();
        cpu.avx512f && cpu.avx512bw && cpu.avx512vnni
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
        let (lo, hi) =
            q.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
        let (lo, hi) = if lo <= hi { (f64::from(lo), f64::from(hi)) } else { (0.0, 0.0) };
        let step = (hi - lo) / 255.0;
        let step = if step > 0.0 && step.is_finite() { step } else { 0.0 };
        // The codes may round any way (f32 here, vectorised): `delta` below measures, in f64,
        // what q̂ = lo + step·v misses of q, and only `delta` enters the bound.
        let (lo32, inv32) = (lo as f32, if step > 0.0 { (1.0 / step) as f32 } else { 0.0 });
        let mut w = vec![0i8; q.len()];
        let (d2, v_sum) = quantise(q, (lo32, inv32), (lo, step), &mut w);
        Self { w, lo, step, v_sum: v_sum as f64, delta: d2.sqrt() * (1.0 + 1e-9) }
    }

    /// `q̂·x̃` for a row (its `Σ u` in `code`) from `wu = Σ w_i u_i`, and a bound on its f64
    /// rounding.
    fn dot(&self, code: &RowCode, wu: i64, dim: usize) -> (f64, f64) {
        // Σ v_i u_i = Σ w_i u_i + 128 Σ u_i, exact in integers.
        let vu = wu as f64 + 128.0 * code.code_sum;
        let (scale, offset) = (f64::from(code.scale), f64::from(code.offset));
        let terms = [
            dim as f64 * self.lo * offset,
            self.lo * scale * code.code_sum,
            self.step * offset * self.v_sum,
            self.step * scale * vu,
        ];
        let rounding = 1e-12 * terms.iter().map(|t| t.abs()).sum::<f64>();
        (terms.iter().sum(), rounding)
    }
}

/// Codes `q` for [`QuantQuery`]: `v_i` from `(lo, 1/step)` in f32 (round half up), stored in `w`
/// as `v_i − 128`; returns `Σ (q_i − (lo + step·v_i))²` measured in f64 from `(lo, step)`, and
/// `Σ v_i`.
fn quantise(q: &[f32], code: (f32, f32), exact: (f64, f64), w: &mut [i8]) -> (f64, u64) {
    #[cfg(target_arch = "x86_64")]
    if dejavu_simd::features().avx512f {
        // SAFETY: the CPU supports AVX-512F, checked just above.
        return unsafe { quantise_avx512(q, code, exact, w) };
    }
    quantise_lanes(q, code, exact, w)
}

/// [`quantise`] compiled for AVX-512 (the same code, vectorised 16 wide).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn quantise_avx512(
    q: &[f32],
    code: (f32, f32),
    exact: (f64, f64),
    w: &mut [i8],
) -> (f64, u64) {
    quantise_lanes(q, code, exact, w)
}

/// [`quantise`] in 16 independent lanes (registers, not a serial sum), then the tail.
#[inline(always)]
fn quantise_lanes(
    q: &[f32],
    (lo32, inv32): (f32, f32),
    (lo, step): (f64, f64),
    w: &mut [i8],
) -> (f64, u64) {
    const L: usize = 16;
    // Round half up by truncation of a value >= 0 (`f32::round` is a libm call).
    let code = |x: f32| ((x - lo32) * inv32 + 0.5).clamp(0.0, 255.0) as u8;
    let (mut d2, mut v_sum) = ([0.0f64; L], [0u64; L]);
    let split = (q.len() / L * L).min(w.len());
    let ((q_body, q_tail), (w_body, w_tail)) = (q.split_at(split), w.split_at_mut(split));
    for (qc, wc) in q_body.chunks_exact(L).zip(w_body.chunks_exact_mut(L)) {
        let (Ok(qc), Ok(wc)) = (<&[f32; L]>::try_from(qc), <&mut [i8; L]>::try_from(wc)) else {
            continue;
        };
        for l in 0..L {
            let c = code(qc[l]);
            wc[l] = (c ^ 0x80) as i8;
            let r = f64::from(qc[l]) - (lo + step * f64::from(c));
            d2[l] += r * r;
            v_sum[l] += u64::from(c);
        }
    }
    let (mut d2, mut v_sum) = (d2.iter().sum::<f64>(), v_sum.iter().sum::<u64>());
    for (&x, wt) in q_tail.iter().zip(w_tail) {
        let c = code(x);
        *wt = (c ^ 0x80) as i8;
        let r = f64::from(x) - (lo + step * f64::from(c));
        d2 += r * r;
        v_sum += u64::from(c);
    }
    (d2, v_sum)
}

/// Screens a group of queries against every row below their `end`s: one pass over the codes.
/// `integer`: quantise the queries too and use the integer dot product (only where
/// [`integer_screen_available`]; else the scalar fallback is slow); otherwise the queries stay f32.
fn screen_group<F>(
    group: &[Query<'_>],
    q0: usize,
    dim: usize,
    norms: &[f32],
    codes: &Codes,
    integer: bool,
    allowed: &F,
) -> Vec<Vec<Bound>>
where
    F: Fn(usize, usize) -> bool + Sync,
{
    let stats: Vec<(f64, f64, f64)> = group
        .iter()
        .map(|q| {
            let (sum, sq) = q.values.iter().fold((0.0f64, 0.0f64), |(s, n), &v| {
                (s + f64::from(v), n + f64::from(v) * f64::from(v))
            });
            (sum, sq.sqrt(), sq)
        })
        .collect();
    let quant: Vec<QuantQuery> = if integer {
        group.iter().map(|q| QuantQuery::new(q.values)).collect()
    } else {
        Vec::new()
    };
    let end = group.iter().map(|q| q.end).max().unwrap_or(0).min(codes.rows.len()).min(norms.len());
    let sqrt_dim = (dim as f64).sqrt();
    let tasks = end.div_ceil(ROWS_PER_TASK);
    let per_task: Vec<Vec<Vec<Bound>>> = (0..tasks)
        .into_par_iter()
        .map(|t| {
            let (r0, r1) = (t * ROWS_PER_TASK, ((t + 1) * ROWS_PER_TASK).min(end));
            let mut found = vec![Vec::new(); group.len()];
            let wanted: Vec<[bool; GROUP]> = (r0..r1)
                .map(|r| {
                    std::array::from_fn(|i| {
                        group.get(i).is_some_and(|q| r < q.end && allowed(q0 + i, r))
                    })
                })
                .collect();
            let sums = if quant.is_empty() {
                Vec::new()
            } else {
                tiled_idots(&quant, codes, dim, r0, &wanted)
            };
            for (t_row, r) in (r0..r1).enumerate() {
                // Every row below `end` has its code, codes and norm, and `wanted` one entry
                // per row of the task: a row skipped here would be a candidate never screened.
                let code = &codes.rows[r];
                let row_codes = &codes.codes[r * dim..(r + 1) * dim];
                let xn2 = norms[r];
                let want = &wanted[t_row];
                let (scale, offset) = (f64::from(code.scale), f64::from(code.offset));
                let xn2 = f64::from(xn2);
                for (i, (list, q)) in found.iter_mut().zip(group).enumerate() {
                    let (Some(&(qsum, qnorm, qn2)), Some(&true)) = (stats.get(i), want.get(i))
                    else {
                        continue;
                    };
                    // `approx` ≈ q·x with |q·x − approx| <= err (docs/algorithms/search.md).
                    let (approx, err) = match quant.get(i) {
                        Some(qq) => {
                            // q·x = q̂·x̃ + (q − q̂)·x̃ + q·(x − x̃), and ||x̃|| <= ||x|| + ε.
                            // One sum per row of the task and query of the group: a
                            // missing one read as 0 would break the bound.
                            let wu = sums[t_row][i];
                            let (d, rounding) = qq.dot(code, wu, dim);
                            (
                                d,
                                qnorm * code.err
                                    + qq.delta * (xn2.sqrt() * (1.0 + SLACK) + code.err)
                                    + rounding,
                            )
                        }
                        None => {
                            let s = code_dot(q.values, row_codes);
                            (
                                scale * s + offset * qsum,
                                qnorm * code.err
                                    + SLACK
                                        * qnorm
                                        * (scale * code.code_norm + offset.abs() * sqrt_dim),
                            )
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
/// (8 × 2 KiB) stay in L1 beside the row tiles streaming past them and the lanes (2 KiB tiles
/// measured faster than 4 KiB and 1 KiB at 8 queries, `cargo bench -p dejavu-index --bench knn
/// -- detect_loops`).
const TILE: usize = 2048;

/// Tiles summed in the i32 lanes of [`tiled_idots`] before the lanes are added into i64: a lane
/// gains at most 4·128·255 = 130 560 per `vpdpbusd`, one per 64 bytes of a tile, so it holds
/// ⌊(2^31 − 1) / 130 560⌋ = 16 448 of them. (2 in the tests, so that they reach the flush.)
const FLUSH_TILES: usize = if cfg!(test) { 2 } else { 16_448 * 64 / TILE };

/// The i32 lanes of one (row, query) pair (16, one AVX-512 register).
type Lanes = [i32; 16];

/// `Σ w_i u_i` for every (row, query) pair of rows `r0..r0 + wanted.len()` that a query of the
/// group wants (the others are left at 0 or computed anyway), tile by tile over the dims: each
/// row tile is loaded once for the whole group and each query tile comes from L1, so a group
/// costs about one pass over the rows' codes. The sums are exact.
fn tiled_idots(
    quant: &[QuantQuery],
    codes: &Codes,
    dim: usize,
    r0: usize,
    wanted: &[[bool; GROUP]],
) -> Vec<[i64; GROUP]> {
    let nq = quant.len().min(GROUP);
    let mut sums = vec![[0i64; GROUP]; wanted.len()];
    let mut lanes = vec![[[0i32; 16]; GROUP]; wanted.len()];
    let flush = |sums: &mut [[i64; GROUP]], lanes: &mut [[Lanes; GROUP]]| {
        for (sum, lane) in sums.iter_mut().zip(lanes.iter_mut()) {
            for (s, l) in sum.iter_mut().zip(lane.iter_mut()) {
                *s += l.iter().map(|&v| i64::from(v)).sum::<i64>();
                *l = [0; 16];
            }
        }
    };
    // Tile `t` of the task's row `i`, the order in which they are read (tile by tile).
    let rows = wanted.len();
    let span =
        |t: usize, i: usize| (r0 + i) * dim + t * TILE..(r0 + i) * dim + ((t + 1) * TILE).min(dim);
    // Every row of the task is stored (`r0 + rows <= codes.rows.len()`): a missing tile is a
    // broken invariant, never a tile of zeros inside an exact bound.
    let tile = |t: usize, i: usize| &codes.codes[span(t, i)];
    // The tile read `lead` turns later, only a prefetch hint: past the last one, none.
    let ahead = |t: usize, i: usize| codes.codes.get(span(t, i)).unwrap_or(&[]);
    // How many row tiles ahead of its turn each is requested from memory (2-8 measured alike,
    // within the bench's noise).
    let lead = 4;
    for (t, c0) in (0..dim).step_by(TILE).enumerate() {
        let c1 = (c0 + TILE).min(dim);
        // A group has at most GROUP queries (nq of them), each quantised to `dim` values.
        let ws: [&[i8]; GROUP] =
            std::array::from_fn(|j| quant.get(j).map_or(&[][..], |q| &q.w[c0..c1]));
        let ws = &ws[..nq];
        for (i, (want, (sum, lane))) in
            wanted.iter().zip(sums.iter_mut().zip(lanes.iter_mut())).enumerate()
        {
            if !want.iter().any(|&w| w) {
                continue;
            }
            let next = t * rows + i + lead;
            idot_tile(ws, tile(t, i), ahead(next / rows, next % rows), lane, sum);
        }
        if (t + 1) % FLUSH_TILES == 0 {
            flush(&mut sums, &mut lanes);
        }
    }
    flush(&mut sums, &mut lanes);
    sums
}

/// Adds `Σ ws[j][l] · u[l]` (over the common length) for each query `j` of a tile: into
/// `lanes[j]` (the integer screen's i32 lanes; `TILE / 64` steps of `vpdpbusd` per lane per tile)
/// and the rest into `tails[j]`. `ahead`: a tile a later call reads, requested from memory
/// meanwhile.
fn idot_tile(
    ws: &[&[i8]],
    u: &[u8],
    ahead: &[u8],
    lanes: &mut [Lanes; GROUP],
    tails: &mut [i64; GROUP],
) {
    #[cfg(target_arch = "x86_64")]
    if integer_screen_available() {
        // SAFETY: the CPU supports AVX-512F, BW and VNNI, checked just above; each kernel reads
        // `N <= ws.len()` query tiles.
        unsafe {
            match ws.len() {
                0 => {}
                1 => idot_tile_vnni::<1, 4>(ws, u, ahead, lanes, tails),
                2 => idot_tile_vnni::<2, 2>(ws, u, ahead, lanes, tails),
                3 => idot_tile_vnni::<3, 2>(ws, u, ahead, lanes, tails),
                4 => idot_tile_vnni::<4, 2>(ws, u, ahead, lanes, tails),
                5 => idot_tile_vnni::<5, 1>(ws, u, ahead, lanes, tails),
                6 => idot_tile_vnni::<6, 1>(ws, u, ahead, lanes, tails),
                7 => idot_tile_vnni::<7, 1>(ws, u, ahead, lanes, tails),
                _ => idot_tile_vnni::<8, 1>(ws, u, ahead, lanes, tails),
            }
        }
        return;
    }
    let _ = (ahead, lanes);
    for (w, t) in ws.iter().zip(tails.iter_mut()) {
        *t += w.iter().zip(u).map(|(&a, &b)| i64::from(a) * i64::from(b)).sum::<i64>();
    }
}

/// [`idot_tile`] for `N` queries with AVX-512 VNNI: `vpdpbusd` multiplies 64 code bytes by 64
/// signed query bytes and adds each group of four products into an i32 lane. Each 64 code bytes
/// are loaded once for the `N` queries; `K` independent accumulators per query (`N·K` chains
/// hide the instruction's latency).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn idot_tile_vnni<const N: usize, const K: usize>(
    ws: &[&[i8]],
    u: &[u8],
    ahead: &[u8],
    lanes: &mut [Lanes; GROUP],
    tails: &mut [i64; GROUP],
) {
    use std::arch::x86_64::*;
    let Some(ws) = ws.get(..N) else { return };
    let n = ws.iter().fold(u.len(), |n, w| n.min(w.len()));
    let wp: [*const i8; N] =
        std::array::from_fn(|j| ws.get(j).map_or(std::ptr::null(), |w| w.as_ptr()));
    let (up, ap) = (u.as_ptr(), ahead.as_ptr());
    let mut acc = [[_mm512_setzero_si512(); K]; N];
    let mut l = 0;
    while l + 64 * K <= n {
        for k in 0..K {
            let off = l + 64 * k;
            if off < ahead.len() {
                // A later tile streams from memory meanwhile (a hint: never faults).
                _mm_prefetch::<_MM_HINT_T0>(ap.wrapping_add(off).cast());
            }
            // SAFETY: off + 64 <= l + 64·K <= n, the length of `u` and of every query tile.
            let c = unsafe { _mm512_loadu_si512(up.add(off).cast()) };
            for (a, &w) in acc.iter_mut().zip(&wp) {
                // SAFETY: as above.
                let x = unsafe { _mm512_loadu_si512(w.add(off).cast()) };
                if let Some(a) = a.get_mut(k) {
                    *a = _mm512_dpbusd_epi32(*a, c, x);
                }
            }
        }
        l += 64 * K;
    }
    while l + 64 <= n {
        // SAFETY: l + 64 <= n, as above.
        let c = unsafe { _mm512_loadu_si512(up.add(l).cast()) };
        for (a, &w) in acc.iter_mut().zip(&wp) {
            // SAFETY: as above.
            let x = unsafe { _mm512_loadu_si512(w.add(l).cast()) };
            if let Some(a) = a.first_mut() {
                *a = _mm512_dpbusd_epi32(*a, c, x);
            }
        }
        l += 64;
    }
    for (((a, w), lane), tail) in acc.iter().zip(ws).zip(lanes.iter_mut()).zip(tails.iter_mut()) {
        let mut sum = a.iter().fold(_mm512_setzero_si512(), |s, &v| _mm512_add_epi32(s, v));
        // SAFETY: `lane` is 16 i32 = 64 bytes (unaligned load and store).
        unsafe {
            sum = _mm512_add_epi32(sum, _mm512_loadu_si512(lane.as_ptr().cast()));
            _mm512_storeu_si512(lane.as_mut_ptr().cast(), sum);
        }
        // The tile's last values (fewer than 64).
        // n <= the length of `u` and of every query tile (above).
        *tail +=
            w[l..n].iter().zip(&u[l..n]).map(|(&a, &b)| i64::from(a) * i64::from(b)).sum::<i64>();
    }
}

/// `Σ q[l] · u[l]` over the common length, summed in f32 within blocks of [`DOT_BLOCK`] values
/// and in f64 across blocks.
fn code_dot(q: &[f32], u: &[u8]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        let cpu = dejavu_simd::features();
        if cpu.avx512f {
            // SAFETY: the CPU supports AVX-512F, checked just above.
            return unsafe { code_dot_avx512(q, u) };
        }
        if cpu.avx2 && cpu.fma {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            return unsafe { code_dot_avx2(q, u) };
        }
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
                let (c, x) =
                    unsafe { (_mm_loadu_si128(up.add(off).cast()), _mm512_loadu_ps(qp.add(off))) };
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
        // end <= n = the shorter length.
        total += q[l..end]
            .iter()
            .zip(&u[l..end])
            .map(|(&x, &c)| f64::from(x) * f64::from(c))
            .sum::<f64>();
        start = end;
    }
    total
}

/// [`code_dot`] with AVX2 and FMA: 8 codes widened to f32 per step, four independent FMA
/// accumulators (32 lanes: at most 32 terms per f32 lane within a block, inside [`SLACK`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn code_dot_avx2(q: &[f32], u: &[u8]) -> f64 {
    use std::arch::x86_64::*;
    let n = q.len().min(u.len());
    let (qp, up) = (q.as_ptr(), u.as_ptr());
    let mut total = 0.0f64;
    let mut start = 0;
    while start < n {
        let end = (start + DOT_BLOCK).min(n);
        let mut acc = [_mm256_setzero_ps(); 4];
        let mut l = start;
        while l + 32 <= end {
            // The codes stream from memory: ask for them well ahead (a hint: no fault past the end).
            _mm_prefetch::<_MM_HINT_T0>(up.wrapping_add(l + PREFETCH).cast());
            for (j, a) in acc.iter_mut().enumerate() {
                let off = l + 8 * j;
                // SAFETY: off + 8 <= l + 32 <= end <= n, the length of both slices: the 8 codes
                // and 8 query values read are in bounds (unaligned loads).
                let (c, x) =
                    unsafe { (_mm_loadl_epi64(up.add(off).cast()), _mm256_loadu_ps(qp.add(off))) };
                *a = _mm256_fmadd_ps(x, _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(c)), *a);
            }
            l += 32;
        }
        // Then 8 at a time (dims that are not a multiple of 32).
        while l + 8 <= end {
            // SAFETY: l + 8 <= end <= n, as above.
            let (c, x) = unsafe { (_mm_loadl_epi64(up.add(l).cast()), _mm256_loadu_ps(qp.add(l))) };
            acc[0] = _mm256_fmadd_ps(x, _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(c)), acc[0]);
            l += 8;
        }
        let sum = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
        let mut lanes = [0.0f32; 8];
        // SAFETY: `lanes` is 8 f32 = 32 bytes (unaligned store).
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), sum) };
        total += lanes.iter().map(|&v| f64::from(v)).sum::<f64>();
        // The tail of the last block (fewer than 8 values).
        // end <= n = the shorter length.
        total += q[l..end]
            .iter()
            .zip(&u[l..end])
            .map(|(&x, &c)| f64::from(x) * f64::from(c))
            .sum::<f64>();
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
    use crate::{MatRef, knn};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn rows(n: usize, dim: usize, seed: u64, relu: bool) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Near-duplicates of a few prototypes, like frames of one place, so that many rows fall
        // within the bound of each other and the selection is exercised.
        let protos: Vec<Vec<f32>> =
            (0..4).map(|_| (0..dim).map(|_| rng.random_range(-1.0f32..1.0)).collect()).collect();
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

    fn screened(
        integer: bool,
        data: &[f32],
        dim: usize,
        queries: &[Vec<f32>],
        ends: &[usize],
        k: usize,
        allowed: impl Fn(usize, usize) -> bool + Sync,
    ) -> Vec<Vec<Neighbour>> {
        let m = MatRef::from_rows(data, dim).expect("valid");
        let norms = crate::search::squared_norms(m);
        let mut codes = Codes::default();
        for r in data.chunks_exact(dim) {
            codes.push(r);
        }
        let qs: Vec<Query<'_>> =
            queries.iter().zip(ends).map(|(q, &end)| Query { values: q, end }).collect();
        knn_screened_as(integer, &qs, m, &norms, &codes, k, f64::INFINITY, allowed)
    }

    /// Every code-dot kernel this CPU has agrees with the exact sum within the screen's slack,
    /// for lengths around the kernels' steps and blocks.
    #[test]
    fn the_code_dot_kernels_agree_with_the_exact_sum() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        for n in [0, 1, 7, 8, 9, 31, 32, 33, 63, 64, 65, 1023, 1024, 1025, 3000, 50_176] {
            let q: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let u: Vec<u8> = (0..n).map(|_| rng.random_range(0..=255u8)).collect();
            let exact: f64 = q.iter().zip(&u).map(|(&x, &c)| f64::from(x) * f64::from(c)).sum();
            let scale: f64 =
                q.iter().zip(&u).map(|(&x, &c)| f64::from(x.abs()) * f64::from(c)).sum();
            let mut kernels: Vec<(&str, f64)> = vec![("dispatched", code_dot(&q, &u))];
            #[cfg(target_arch = "x86_64")]
            {
                let cpu = dejavu_simd::features();
                if cpu.avx2 && cpu.fma {
                    // SAFETY: the CPU supports AVX2 and FMA, checked just above.
                    kernels.push(("avx2", unsafe { code_dot_avx2(&q, &u) }));
                }
                if cpu.avx512f {
                    // SAFETY: the CPU supports AVX-512F, checked just above.
                    kernels.push(("avx512", unsafe { code_dot_avx512(&q, &u) }));
                }
            }
            for (name, got) in kernels {
                assert!(
                    (got - exact).abs() <= SLACK * scale + 1e-9,
                    "{name}, length {n}: {got} against {exact}"
                );
            }
        }
    }

    #[test]
    fn equals_the_gemm_search_exactly() {
        // 9000: several tiles of the integer screen, the last one partial.
        for (relu, dim, seed) in
            [(true, 1000, 1), (false, 333, 2), (true, 2049, 3), (true, 9000, 4)]
        {
            let n = 300;
            let data = rows(n, dim, seed, relu);
            let queries: Vec<Vec<f32>> = rows(GROUP + 3, dim, seed + 50, relu)
                .chunks_exact(dim)
                .map(<[f32]>::to_vec)
                .collect();
            let ends: Vec<usize> = (0..queries.len()).map(|i| n - 20 * i).collect();
            let allowed = |q: usize, r: usize| r < n - 20 * q && (q + r) % 5 != 2;
            for k in [1, 3, 10] {
                let flat: Vec<f32> = queries.concat();
                let want = knn(
                    MatRef::from_rows(&flat, dim).expect("q"),
                    MatRef::from_rows(&data, dim).expect("r"),
                    k,
                    allowed,
                )
                .expect("knn");
                for integer in modes() {
                    let got = screened(integer, &data, dim, &queries, &ends, k, allowed);
                    // Same rows, same distances, bit for bit (the same exact re-scoring).
                    assert_eq!(
                        got, want,
                        "relu {relu}, dim {dim}, k {k}, integer screen {integer}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_integer_dots_are_exact_for_every_group_size_length_and_extreme() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        // Lengths around the 64-byte step, the tile, and past the flush (every 2 tiles in tests).
        for dim in [1usize, 63, 64, 65, 257, 4095, 4096, 4097, 3 * TILE + 17, 5 * TILE] {
            for nq in 1..=GROUP {
                let rows = 3;
                for extreme in [false, true] {
                    let quant: Vec<QuantQuery> = (0..nq)
                        .map(|_| {
                            let w = (0..dim)
                                .map(|_| {
                                    if extreme {
                                        i8::MIN
                                    } else {
                                        rng.random_range(i8::MIN..=i8::MAX)
                                    }
                                })
                                .collect();
                            QuantQuery { w, lo: 0.0, step: 0.0, v_sum: 0.0, delta: 0.0 }
                        })
                        .collect();
                    let codes = Codes {
                        codes: (0..rows * dim)
                            .map(|_| if extreme { u8::MAX } else { rng.random_range(0..=u8::MAX) })
                            .collect(),
                        rows: Vec::new(),
                    };
                    // The middle row is wanted by nobody: skipped, left at 0.
                    let wanted = [[true; GROUP], [false; GROUP], [true; GROUP]];
                    let got = tiled_idots(&quant, &codes, dim, 0, &wanted);
                    for (r, sums) in got.iter().enumerate() {
                        for (j, q) in quant.iter().enumerate() {
                            let u = &codes.codes[r * dim..(r + 1) * dim];
                            let want = if r == 1 {
                                0
                            } else {
                                q.w.iter().zip(u).map(|(&a, &b)| i64::from(a) * i64::from(b)).sum()
                            };
                            assert_eq!(
                                sums[j], want,
                                "dim {dim}, {nq} queries, extreme {extreme}, row {r}, query {j}"
                            );
                        }
                    }
                }
            }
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
                    let d2 =
                        crate::search::exact_sq_distance(&q, &data[b.row * dim..(b.row + 1) * dim]);
                    assert!(
                        b.lo <= d2 && d2 <= b.hi,
                        "dim {dim}, integer {integer}, row {}: {} not in [{}, {}]",
                        b.row,
                        d2,
                        b.lo,
                        b.hi
                    );
                    assert!(
                        b.hi - b.lo < 0.2,
                        "dim {dim}, integer {integer}: bound too loose to be useful: {}",
                        b.hi - b.lo
                    );
                }
            }
        }
    }

    #[test]
    fn constant_and_zero_rows_are_coded_exactly() {
        let dim = 10;
        let data: Vec<f32> =
            [vec![0.0f32; dim], vec![0.3f32; dim], (0..dim).map(|i| i as f32).collect()].concat();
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
            let all =
                knn_screened_as(integer, &qs, m, &norms, &codes, 1, f64::INFINITY, |_, _| true);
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
