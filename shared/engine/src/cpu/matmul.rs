//! Our own AVX-512 matrix multiply for the convolutions: `C = A B + bias`, then an optional
//! (leaky) ReLU, with `A` the layer's weights packed once into panels of [`MR`] rows and `B` the
//! column matrix (or the input itself for 1x1 convolutions) read in place.
//!
//! Convolution shapes are small and lopsided (`M` = 16..256 output channels, `K` = 16..576,
//! `N` = thousands of pixels), where a general GEMM loses much of its speed to packing `B` and
//! to its edges: here `B` is never packed (each micro tile reads [`NR`] consecutive pixels of
//! `K` rows straight from the column matrix, which the callers keep in L2), the weights are
//! packed at planning time, the last pixels of a row are handled with masked loads and stores,
//! and bias + activation are applied to the accumulators before the one store of `C`.
//!
//! The micro tile is `MR x NR` = 8 output channels x 48 pixels: 24 AVX-512 accumulators, per
//! `k` three vector loads of `B` and eight broadcasts of `A`. Without AVX-512 ([`available`]
//! false) the callers fall back to the `gemm` crate.

/// Rows (output channels) per packed weight panel and micro tile.
pub const MR: usize = 8;
/// Vectors of 16 pixels per micro tile.
const NV: usize = 3;
/// Pixels (columns of `B` and `C`) per micro tile.
pub const NR: usize = 16 * NV;

/// Set (tests only) to make the convolutions use the `gemm` crate even where AVX-512 is present.
pub static FORCE_FALLBACK: std::sync::atomic::AtomicBool =
    std::sync::atomic::AtomicBool::new(false);

/// Whether this CPU runs [`matmul_bias_act`] (AVX-512F, [`dejavu_simd::features`]) and
/// [`FORCE_FALLBACK`] is not set.
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        dejavu_simd::features().avx512f
            && !FORCE_FALLBACK.load(std::sync::atomic::Ordering::Relaxed)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Floats [`pack`] produces for `m x k` weights.
pub fn packed_len(m: usize, k: usize) -> usize {
    m.div_ceil(MR) * MR * k
}

/// Packs the row-major `m x k` matrix `a` (row stride `lda`) into panels of [`MR`] rows, each
/// stored `k`-major (`[panel][k][MR]`), the last panel padded with zero rows.
pub fn pack(a: &[f32], m: usize, k: usize, lda: usize) -> Vec<f32> {
    let mut out = vec![0.0; packed_len(m, k)];
    for (p, panel) in out.chunks_exact_mut(MR * k).enumerate() {
        for r in 0..MR {
            let row = p * MR + r;
            if row >= m {
                break;
            }
            let src = &a[row * lda..row * lda + k];
            for (kk, &v) in src.iter().enumerate() {
                panel[kk * MR + r] = v;
            }
        }
    }
    out
}

/// `C (m x n, row stride ldc) = act(A B + bias)`: `ap` is `A` (`m x k`) as [`pack`] packed it,
/// starting at a panel boundary; `B` is `k x n` with row stride `ldb`; `bias` has `m` values.
///
/// # Safety
/// [`available`] must be true; `ap` must hold `packed_len(m, k)` floats, `b` `k` rows of `n`
/// readable floats at stride `ldb`, `c` `m` rows of `n` writable floats at stride `ldc` that
/// no other thread accesses meanwhile and that do not overlap `ap`, `b` or `bias`.
#[allow(clippy::too_many_arguments)]
pub unsafe fn matmul_bias_act(
    m: usize,
    n: usize,
    k: usize,
    ap: *const f32,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    bias: &[f32],
    relu: Option<f32>,
) {
    debug_assert!(bias.len() >= m);
    #[cfg(target_arch = "x86_64")]
    // SAFETY: forwarded from the caller.
    unsafe {
        avx512::matmul(m, n, k, ap, b, ldb, c, ldc, bias.as_ptr(), relu)
    };
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (m, n, k, ap, b, ldb, c, ldc, relu);
        unreachable!("matmul_bias_act without AVX-512");
    }
}

/// Rows of output a vector of 16 grid positions can touch (grids at least [`GRID_MIN_WIDTH`]
/// wide).
const SEGS: usize = 2;
/// Narrowest grid row [`conv_grid`] takes. (Narrower grids, 13x13 maps with padding, would
/// need a third store per vector and ran slower than im2col + [`matmul_bias_act`] there.)
pub const GRID_MIN_WIDTH: usize = 16;

/// A convolution read straight from its prepared input (no column matrix): `C (m x OH*OW,
/// channel stride ldc) = act(A B + bias)` where column `p` of `B` is grid position `p` and row
/// `kk` is tap `kk`: `B[kk][p] = b[offs[kk] + p]`. Grid position `p` is output pixel
/// `(p / wg, p % wg)` when `p % wg < ow`; the other positions are computed and dropped. Only
/// positions `< npos` are stored; `c` is the output of grid row 0.
///
/// # Safety
/// [`available`] must be true, `wg >= GRID_MIN_WIDTH`, `ow <= wg`; `ap` holds
/// `packed_len(m, k)` floats; `b + offs[kk] + p` is readable for every tap and every
/// `p < npos.next_multiple_of(NR)`; `c` as in [`matmul_bias_act`] for the stored pixels.
#[allow(clippy::too_many_arguments)]
pub unsafe fn conv_grid(
    m: usize,
    k: usize,
    ap: *const f32,
    b: *const f32,
    offs: &[usize],
    npos: usize,
    wg: usize,
    ow: usize,
    c: *mut f32,
    ldc: usize,
    bias: &[f32],
    relu: Option<f32>,
) {
    debug_assert!(bias.len() >= m && offs.len() >= k && wg >= GRID_MIN_WIDTH && ow <= wg);
    #[cfg(target_arch = "x86_64")]
    // SAFETY: forwarded from the caller.
    unsafe {
        avx512::grid(m, k, ap, b, offs.as_ptr(), npos, wg, ow, c, ldc, bias.as_ptr(), relu)
    };
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (m, k, ap, b, offs, npos, wg, ow, c, ldc, relu);
        unreachable!("conv_grid without AVX-512");
    }
}

/// The output segments of the 16 grid positions from `p0`: up to [`SEGS`] (lane mask, output
/// index of lane 0) pairs, unused ones with mask 0.
fn segments(p0: usize, npos: usize, wg: usize, ow: usize) -> [(u16, isize); SEGS] {
    let mut out = [(0u16, 0isize); SEGS];
    let lanes = npos.saturating_sub(p0).min(16);
    let (mut i0, mut n) = (0, 0);
    while i0 < lanes && n < SEGS {
        let p = p0 + i0;
        let (o, j) = (p / wg, p % wg);
        let len = (wg - j).min(16 - i0);
        if j < ow {
            let hi = (i0 + len.min(ow - j)).min(lanes);
            if hi > i0 {
                let mask = (((1u32 << hi) - 1) & !((1u32 << i0) - 1)) as u16;
                out[n] = (mask, (o * ow + j) as isize - i0 as isize);
                n += 1;
            }
        }
        i0 += len;
    }
    out
}

/// Taps (rows of `B`) per pass over a block of [`NR`] columns: `KC x NR` floats (24 KiB) stay
/// in L1 while every weight panel reads them.
const KC: usize = 128;

/// Splits `k` into passes of at most about [`KC`] (no split up to `KC * 3 / 2`): `(passes, per)`.
fn k_passes(k: usize) -> (usize, usize) {
    let passes = if k <= KC * 3 / 2 { 1 } else { k.div_ceil(KC) };
    (passes, k.div_ceil(passes))
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{MR, NR, NV, SEGS, k_passes, segments};

    /// Rows of `B` ahead to prefetch.
    const PF: usize = 6;

    /// Which pass over `K` a tile computes: the first starts from zero, later ones from the
    /// partial sums stored in `C`; only the last adds the bias and applies the activation.
    #[derive(Clone, Copy)]
    struct Pass {
        first: bool,
        last: bool,
    }

    /// See [`super::matmul_bias_act`]. Pixel blocks of [`NR`] outermost, then passes of up to
    /// `KC` rows of `B` (one `KC x NR` piece, read by every weight panel in turn from L1).
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn matmul(
        m: usize,
        n: usize,
        k: usize,
        ap: *const f32,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
        bias: *const f32,
        relu: Option<f32>,
    ) {
        let panels = m.div_ceil(MR);
        let (passes, per) = k_passes(k);
        let mut j0 = 0;
        while j0 < n {
            let nb = (n - j0).min(NR);
            let nv = nb.div_ceil(16);
            let last = nb - 16 * (nv - 1);
            let mask: __mmask16 = if last == 16 { 0xffff } else { (1u16 << last) - 1 };
            for q in 0..passes {
                let (k0, k1) = (q * per, ((q + 1) * per).min(k));
                let pass = Pass { first: q == 0, last: q + 1 == passes };
                for p in 0..panels {
                    let rows = (m - p * MR).min(MR);
                    // SAFETY: taps k0..k1 of panel p of ap, rows k0..k1 and columns j0.. of b,
                    // rows p*MR.. of c and bias (the caller's contract).
                    unsafe {
                        let (a, bb, cc, bi) = (
                            ap.add(p * MR * k + k0 * MR),
                            b.add(k0 * ldb + j0),
                            c.add(p * MR * ldc + j0),
                            bias.add(p * MR),
                        );
                        match nv {
                            3 => {
                                tile::<3>(k1 - k0, a, bb, ldb, mask, cc, ldc, rows, bi, relu, pass)
                            }
                            2 => {
                                tile::<2>(k1 - k0, a, bb, ldb, mask, cc, ldc, rows, bi, relu, pass)
                            }
                            _ => {
                                tile::<1>(k1 - k0, a, bb, ldb, mask, cc, ldc, rows, bi, relu, pass)
                            }
                        }
                    }
                }
            }
            j0 += nb;
        }
        const { assert!(NV == 3) };
    }

    /// See [`super::conv_grid`]: blocks of [`NR`] grid positions outermost, then passes over
    /// the taps as in [`matmul`].
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn grid(
        m: usize,
        k: usize,
        ap: *const f32,
        b: *const f32,
        offs: *const usize,
        npos: usize,
        wg: usize,
        ow: usize,
        c: *mut f32,
        ldc: usize,
        bias: *const f32,
        relu: Option<f32>,
    ) {
        let panels = m.div_ceil(MR);
        let (passes, per) = k_passes(k);
        let mut p0 = 0;
        while p0 < npos {
            let nb = (npos - p0).min(NR);
            let nv = nb.div_ceil(16);
            let mut segs = [[(0u16, 0isize); SEGS]; NV];
            for (j, sg) in segs.iter_mut().enumerate().take(nv) {
                *sg = segments(p0 + 16 * j, npos, wg, ow);
            }
            for q in 0..passes {
                let (k0, k1) = (q * per, ((q + 1) * per).min(k));
                let pass = Pass { first: q == 0, last: q + 1 == passes };
                for p in 0..panels {
                    let rows = (m - p * MR).min(MR);
                    // SAFETY: taps k0..k1 of panel p of ap and of offs; grid positions p0.. of
                    // b; output rows p*MR.. of c and bias (the caller's contract).
                    unsafe {
                        let (a, bb, o, cc, bi) = (
                            ap.add(p * MR * k + k0 * MR),
                            b.add(p0),
                            offs.add(k0),
                            c.add(p * MR * ldc),
                            bias.add(p * MR),
                        );
                        let kc = k1 - k0;
                        match nv {
                            3 => grid_tile::<3>(kc, a, bb, o, &segs, cc, ldc, rows, bi, relu, pass),
                            2 => grid_tile::<2>(kc, a, bb, o, &segs, cc, ldc, rows, bi, relu, pass),
                            _ => grid_tile::<1>(kc, a, bb, o, &segs, cc, ldc, rows, bi, relu, pass),
                        }
                    }
                }
            }
            p0 += nb;
        }
    }

    /// One micro tile of [`grid`]: `rows` (<= MR) output channels x `16 * V` grid positions,
    /// loaded (after the first pass) and stored through their segments (a masked store of
    /// mask 0 stores nothing: no branches on the segments).
    #[target_feature(enable = "avx512f")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn grid_tile<const V: usize>(
        k: usize,
        a: *const f32,
        b: *const f32,
        offs: *const usize,
        segs: &[[(u16, isize); SEGS]; NV],
        c: *mut f32,
        ldc: usize,
        rows: usize,
        bias: *const f32,
        relu: Option<f32>,
        pass: Pass,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; MR];
        if !pass.first {
            for (i, row) in acc.iter_mut().enumerate() {
                if i < rows {
                    for (j, r) in row.iter_mut().enumerate() {
                        for &(mask, at) in &segs[j] {
                            // SAFETY: the partial sums this tile stored in the previous pass
                            // (masked lanes are not accessed).
                            *r = unsafe {
                                _mm512_mask_loadu_ps(
                                    *r,
                                    mask,
                                    c.wrapping_add(i * ldc).wrapping_offset(at),
                                )
                            };
                        }
                    }
                }
            }
        }
        let mut ap = a;
        for kk in 0..k {
            // SAFETY: tap kk's row of B at these positions (the caller's contract).
            let bp = unsafe { b.add(*offs.add(kk)) };
            let mut bv = [_mm512_setzero_ps(); V];
            for (j, v) in bv.iter_mut().enumerate() {
                // SAFETY: as above.
                *v = unsafe { _mm512_loadu_ps(bp.add(16 * j)) };
            }
            for (i, row) in acc.iter_mut().enumerate() {
                // SAFETY: MR packed weights per k.
                let w = _mm512_set1_ps(unsafe { *ap.add(i) });
                for (r, v) in row.iter_mut().zip(&bv) {
                    *r = _mm512_fmadd_ps(w, *v, *r);
                }
            }
            // SAFETY: within the panel (the last step lands one past it, not dereferenced).
            ap = unsafe { ap.add(MR) };
        }
        let zero = _mm512_setzero_ps();
        for (i, row) in acc.iter().enumerate() {
            if i < rows {
                // SAFETY: rows < MR valid bias values.
                let bi = _mm512_set1_ps(unsafe { *bias.add(i) });
                for (j, &r) in row.iter().enumerate() {
                    let v = if pass.last { act(_mm512_add_ps(r, bi), relu, zero) } else { r };
                    for &(mask, at) in &segs[j] {
                        // SAFETY: the unmasked lanes are output pixels of row i (masked lanes
                        // are not accessed, so the base may lie outside the row).
                        unsafe {
                            _mm512_mask_storeu_ps(
                                c.wrapping_add(i * ldc).wrapping_offset(at),
                                mask,
                                v,
                            )
                        };
                    }
                }
            }
        }
    }

    /// The fused activation on one vector.
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn act(v: __m512, relu: Option<f32>, zero: __m512) -> __m512 {
        match relu {
            None => v,
            Some(0.0) => _mm512_max_ps(v, zero),
            Some(s) => {
                let pos = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, zero);
                _mm512_mask_blend_ps(pos, _mm512_mul_ps(v, _mm512_set1_ps(s)), v)
            }
        }
    }

    /// One micro tile: `rows` (<= MR) output channels x `16 * V` pixels, the last vector of
    /// pixels masked by `mask`; partial sums in `C` between passes.
    #[target_feature(enable = "avx512f")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const V: usize>(
        k: usize,
        a: *const f32,
        b: *const f32,
        ldb: usize,
        mask: __mmask16,
        c: *mut f32,
        ldc: usize,
        rows: usize,
        bias: *const f32,
        relu: Option<f32>,
        pass: Pass,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; MR];
        if !pass.first {
            for (i, row) in acc.iter_mut().enumerate() {
                if i < rows {
                    for (j, r) in row.iter_mut().enumerate() {
                        // SAFETY: this tile's output pixels, stored by the previous pass.
                        *r = unsafe {
                            _mm512_maskz_loadu_ps(
                                if j + 1 == V { mask } else { 0xffff },
                                c.add(i * ldc + 16 * j),
                            )
                        };
                    }
                }
            }
        }
        let (mut ap, mut bp) = (a, b);
        for _ in 0..k {
            if PF > 0 {
                for j in 0..V {
                    // A prefetch never faults: rows of B lie far apart when B is read in place.
                    _mm_prefetch::<_MM_HINT_T0>(bp.wrapping_add(PF * ldb + 16 * j) as *const i8);
                }
            }
            let mut bv = [_mm512_setzero_ps(); V];
            for (j, v) in bv.iter_mut().enumerate() {
                // SAFETY: row of b with at least the masked pixels readable.
                *v = unsafe {
                    if j + 1 == V {
                        _mm512_maskz_loadu_ps(mask, bp.add(16 * j))
                    } else {
                        _mm512_loadu_ps(bp.add(16 * j))
                    }
                };
            }
            for (i, row) in acc.iter_mut().enumerate() {
                // SAFETY: MR packed weights per k.
                let w = _mm512_set1_ps(unsafe { *ap.add(i) });
                for (r, v) in row.iter_mut().zip(&bv) {
                    *r = _mm512_fmadd_ps(w, *v, *r);
                }
            }
            // SAFETY: advancing within the panel and the rows of b (the last step lands one
            // past the end and is not dereferenced).
            unsafe {
                ap = ap.add(MR);
                bp = bp.add(ldb);
            }
        }
        let zero = _mm512_setzero_ps();
        for (i, row) in acc.iter().enumerate() {
            if i < rows {
                // SAFETY: rows < MR valid bias values and output rows.
                let bi = _mm512_set1_ps(unsafe { *bias.add(i) });
                for (j, &r) in row.iter().enumerate() {
                    let v = if pass.last { act(_mm512_add_ps(r, bi), relu, zero) } else { r };
                    // SAFETY: output row i, pixels of this tile (the last vector masked).
                    unsafe {
                        let dst = c.add(i * ldc + 16 * j);
                        if j + 1 == V {
                            _mm512_mask_storeu_ps(dst, mask, v);
                        } else {
                            _mm512_storeu_ps(dst, v);
                        }
                    }
                }
            }
        }
    }
}
