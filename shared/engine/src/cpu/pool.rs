//! Max and average pooling with Caffe's semantics.
//!
//! Output size: `ceil((in + 2*pad - k) / stride) + 1` (or floor for
//! [`RoundMode::Floor`](dejavu_net::RoundMode::Floor)); with padding, a last window that would
//! start inside the right/bottom padding is dropped. Each window is clipped to the padded input;
//! average pooling divides by the size of that clipped window (padding included), then the
//! window is clipped to the real input for reading.

use dejavu_net::shapes::{pool_geometry, pool_out};
use dejavu_net::{PoolMethod, PoolParams, Shape};

/// A pooling layer with its window resolved (global pooling becomes a full-input window).
#[derive(Clone, Debug)]
pub struct PoolKernel {
    /// Max or average.
    pub method: PoolMethod,
    /// Window height.
    pub kh: usize,
    /// Window width.
    pub kw: usize,
    /// Vertical stride.
    pub sh: usize,
    /// Horizontal stride.
    pub sw: usize,
    /// Vertical padding.
    pub ph: usize,
    /// Horizontal padding.
    pub pw: usize,
    /// Input shape of one image.
    pub input: Shape,
    /// Output shape of one image.
    pub output: Shape,
}

impl PoolKernel {
    /// Resolves `p` for `input` (global pooling, output size); the error says why the window
    /// does not fit.
    pub fn new(p: &PoolParams, input: Shape) -> Result<Self, String> {
        let g = pool_geometry(p, input);
        let oh = pool_out(input.h, g.kernel_h, g.stride_h, g.pad_h, g.round)?;
        let ow = pool_out(input.w, g.kernel_w, g.stride_w, g.pad_w, g.round)?;
        Ok(Self {
            method: p.method,
            kh: g.kernel_h,
            kw: g.kernel_w,
            sh: g.stride_h,
            sw: g.stride_w,
            ph: g.pad_h,
            pw: g.pad_w,
            input,
            output: Shape::new(input.c, oh, ow),
        })
    }

    /// Whether the window is the whole (unpadded) plane: a plain reduction per channel.
    pub fn is_global(&self) -> bool {
        self.kh == self.input.h
            && self.kw == self.input.w
            && self.ph == 0
            && self.pw == 0
            && self.output.h == 1
            && self.output.w == 1
    }

    /// Width of the padded row buffer: the input row with `pw` fill values on the left and
    /// enough on the right for the last (ceil-mode) window, plus one stride (stride-2 passes
    /// read whole pairs).
    fn row_len(&self) -> usize {
        (self.input.w + 2 * self.pw).max((self.output.w.max(1) - 1) * self.sw + self.kw) + self.sw
    }

    /// Pools one channel plane `x` (`H x W`) into `y` (`OH x OW`).
    pub fn run_plane(&self, x: &[f32], y: &mut [f32]) {
        self.run_channels(x, y);
    }

    /// Pools consecutive channel planes: `x` holds whole `H x W` planes, `y` the matching
    /// `OH x OW` planes (as many channels as both hold).
    ///
    /// Per output row, the window's input rows are reduced element-wise into one padded row
    /// (fill: `f32::MIN` for max, 0 for average), then each output reduces its `kw` values of
    /// that row; windows never need clipping there. Average divides by Caffe's window size
    /// (clipped to the padded input, padding included).
    pub fn run_channels(&self, x: &[f32], y: &mut [f32]) {
        let (ip, op) = (self.input.h * self.input.w, self.output.h * self.output.w);
        if ip == 0 || op == 0 {
            return;
        }
        if self.is_global() {
            super::simd::simd(
                #[inline(always)]
                || {
                    for (o, xc) in y.iter_mut().zip(x.chunks_exact(ip)) {
                        *o = match self.method {
                            PoolMethod::Max => {
                                xc.iter().fold(f32::MIN, |m, &v| if v > m { v } else { m })
                            }
                            PoolMethod::Ave => sum(xc) / ip as f32,
                        };
                    }
                },
            );
            return;
        }
        if self.is_max3s2() {
            for (yc, xc) in y.chunks_exact_mut(op).zip(x.chunks_exact(ip)) {
                // SAFETY: yc holds the whole output plane.
                unsafe { self.max3s2_rows(xc, yc.as_mut_ptr(), 0, self.output.h) };
            }
            return;
        }
        if self.is_same_max() {
            ROW.with(|buf| {
                let mut buf = buf.borrow_mut();
                if buf.len() < ip {
                    buf.resize(ip, 0.0);
                }
                let v = &mut buf[..ip];
                super::simd::simd(
                    #[inline(always)]
                    || {
                        for (yc, xc) in y.chunks_exact_mut(op).zip(x.chunks_exact(ip)) {
                            self.same_max_plane(xc, yc, v);
                        }
                    },
                );
            });
            return;
        }
        self.with_row_buffers(|row, tmp| {
            super::simd::simd(
                #[inline(always)]
                || {
                    for (yc, xc) in y.chunks_exact_mut(op).zip(x.chunks_exact(ip)) {
                        self.plane(xc, yc, 0, row, tmp);
                    }
                },
            );
        });
    }

    /// Runs `f` with this thread's row buffers: the padded row, then room for the even and odd
    /// halves of stride-2 passes.
    fn with_row_buffers(&self, f: impl FnOnce(&mut [f32], &mut [f32])) {
        ROW.with(|row| {
            let mut row = row.borrow_mut();
            let len = self.row_len();
            let need = len + 2 * (len / 2 + 2);
            if row.len() < need {
                row.resize(need, 0.0);
            }
            let (row, tmp) = row[..need].split_at_mut(len);
            f(row, tmp);
        });
    }

    /// Whether [`Self::run_rows`] applies (windowed pooling; not global or same-size pooling).
    pub fn splits_rows(&self) -> bool {
        !self.is_global()
            && !self.is_same_max()
            && self.input.h * self.input.w > 0
            && self.output.h * self.output.w > 0
    }

    /// Pools output rows `[r0, r1)` of every channel of `x` (the whole input) into `y`, so that
    /// threads can split a plane by rows the way the convolutions split their outputs.
    ///
    /// # Safety
    /// `y` points to `C * OH * OW` writable floats of which no other thread accesses these rows
    /// meanwhile; `r0 <= r1 <= OH`; [`Self::splits_rows`] holds.
    pub unsafe fn run_rows(&self, x: &[f32], y: *mut f32, r0: usize, r1: usize) {
        let (ip, op, ow) =
            (self.input.h * self.input.w, self.output.h * self.output.w, self.output.w);
        assert!(
            x.len() >= self.input.len() && r0 <= r1 && r1 <= self.output.h,
            "pool: rows out of range"
        );
        if self.is_max3s2() {
            for (c, xc) in x.chunks_exact(ip).take(self.input.c).enumerate() {
                // SAFETY: channel c's plane of y (the caller's contract for rows r0..r1).
                unsafe { self.max3s2_rows(xc, y.add(c * op), r0, r1) };
            }
            return;
        }
        self.with_row_buffers(|row, tmp| {
            super::simd::simd(
                #[inline(always)]
                || {
                    for (c, xc) in x.chunks_exact(ip).take(self.input.c).enumerate() {
                        // SAFETY: rows [r0, r1) of channel c (the caller's contract).
                        let yc = unsafe {
                            std::slice::from_raw_parts_mut(y.add(c * op + r0 * ow), (r1 - r0) * ow)
                        };
                        self.plane(xc, yc, r0, row, tmp);
                    }
                },
            );
        });
    }

    /// Max pooling 3x3 with stride 2 and no padding (SqueezeNet's, CaffeNet's and GoogLeNet's
    /// reducing pools) on a CPU with AVX-512: [`Self::max3s2_rows`].
    fn is_max3s2(&self) -> bool {
        matches!(self.method, PoolMethod::Max)
            && (self.kh, self.kw, self.sh, self.sw, self.ph, self.pw) == (3, 3, 2, 2, 0, 0)
            && super::matmul::available()
    }

    /// Output rows `[r0, r1)` of one plane for [`Self::is_max3s2`]: per output row, the
    /// (up to) three input rows reduced into one, 16 values a step, and each output takes its
    /// even, odd and next even value of that row, gathered 16 at a time with two-register
    /// permutes. Windows past the right or bottom edge (Caffe's ceil mode) are clipped: the
    /// reduced row reads `f32::MIN` past its end.
    ///
    /// # Safety
    /// `x` is one `H x W` plane, `y` points to its `OH x OW` output plane, whose rows
    /// `[r0, r1)` no other thread accesses meanwhile; [`Self::is_max3s2`] holds.
    unsafe fn max3s2_rows(&self, x: &[f32], y: *mut f32, r0: usize, r1: usize) {
        let (h, w, ow) = (self.input.h, self.input.w, self.output.w);
        assert!(x.len() >= h * w && r1 <= self.output.h && (ow == 0 || 2 * (ow - 1) < w));
        for i in r0..r1 {
            let rows = (2 * i..(2 * i + 3).min(h)).map(|r| &x[r * w..(r + 1) * w]);
            // SAFETY: y's row i (the caller's contract); windows start inside the row (asserted).
            #[cfg(target_arch = "x86_64")]
            unsafe {
                max3s2_avx512::row(rows, w, y.add(i * ow), ow)
            };
            #[cfg(not(target_arch = "x86_64"))]
            {
                let _ = rows;
                unreachable!("max3s2 without AVX-512");
            }
        }
    }

    /// Max pooling with stride 1, an odd square window and "same" padding (GoogLeNet's
    /// inception pools): the output has the input's size.
    fn is_same_max(&self) -> bool {
        matches!(self.method, PoolMethod::Max)
            && self.sh == 1
            && self.sw == 1
            && self.kh == self.kw
            && self.kh % 2 == 1
            && self.ph == self.kh / 2
            && self.pw == self.kw / 2
            && self.output.h == self.input.h
            && self.output.w == self.input.w
    }

    /// [`Self::is_same_max`] on a whole plane at once (small planes have rows too short for
    /// the vector units): the vertical pass is a max of the plane with itself shifted by whole
    /// rows, the horizontal pass a max with itself shifted by one value, then the `p` columns
    /// at each row end (whose shifted neighbours belong to the next row) are redone directly.
    #[inline(always)]
    fn same_max_plane(&self, x: &[f32], y: &mut [f32], v: &mut [f32]) {
        let (h, w) = (self.input.h, self.input.w);
        let n = h * w;
        let p = self.kh / 2;
        if p == 1 {
            max3(&mut v[..n], &x[..n], w);
            max3(&mut y[..n], v, 1);
        } else {
            v.copy_from_slice(&x[..n]);
            for d in 1..=p.min(h.saturating_sub(1)) {
                // Row r takes rows r - d and r + d.
                vmax(&mut v[d * w..n], &x[..n - d * w]);
                vmax(&mut v[..n - d * w], &x[d * w..n]);
            }
            y[..n].copy_from_slice(v);
            for d in 1..=p.min(w.saturating_sub(1)) {
                vmax(&mut y[d..n], &v[..n - d]);
                vmax(&mut y[..n - d], &v[d..n]);
            }
        }
        // Row ends: values j < p and j >= w - p took neighbours from the adjacent rows.
        for r in 0..h {
            let vr = &v[r * w..(r + 1) * w];
            let yr = &mut y[r * w..(r + 1) * w];
            for j in (0..p.min(w)).chain(w.saturating_sub(p).max(p.min(w))..w) {
                let (a, b) = (j.saturating_sub(p), (j + p + 1).min(w));
                yr[j] = vr[a..b].iter().fold(f32::MIN, |m, &t| if t > m { t } else { m });
            }
        }
    }

    /// Output rows `r0..` of one plane (as many as `y` holds).
    #[inline(always)]
    fn plane(&self, x: &[f32], y: &mut [f32], r0: usize, row: &mut [f32], tmp: &mut [f32]) {
        let (h, w) = (self.input.h, self.input.w);
        let (oh_n, ow_n) = (self.output.h, self.output.w);
        let max = matches!(self.method, PoolMethod::Max);
        let fill = if max { f32::MIN } else { 0.0 };
        let pw = self.pw;
        row[..pw].fill(fill);
        row[pw + w..].fill(fill);
        for (i, yr) in y.chunks_exact_mut(ow_n).enumerate().take(oh_n.saturating_sub(r0)) {
            let oh = r0 + i;
            let hs = (oh * self.sh) as isize - self.ph as isize;
            let he = (hs + self.kh as isize).min((h + self.ph) as isize);
            let hs0 = hs.max(0) as usize;
            let he0 = (he.min(h as isize) as usize).max(hs0);
            let mid = &mut row[pw..pw + w];
            let rows = &x[hs0 * w..he0 * w];
            let mut it = rows.chunks_exact(w);
            let (r0, r1) = (it.next(), it.next());
            match (r0, r1) {
                (None, _) => mid.fill(fill),
                (Some(a), None) => mid.copy_from_slice(a),
                (Some(a), Some(b)) => {
                    // First two (or three) rows in one out-of-place pass, the rest in place.
                    let op = |u: f32, v: f32| if max { mx(u, v) } else { u + v };
                    match it.next() {
                        Some(c) => mid
                            .iter_mut()
                            .zip(a)
                            .zip(b)
                            .zip(c)
                            .for_each(|(((m, &u), &v), &t)| *m = op(op(u, v), t)),
                        None => {
                            mid.iter_mut().zip(a).zip(b).for_each(|((m, &u), &v)| *m = op(u, v))
                        }
                    }
                    for r in it {
                        mid.iter_mut().zip(r).for_each(|(m, &v)| *m = op(*m, v));
                    }
                }
            }
            match (max, self.kw, self.sw) {
                (true, 3, 2) => hreduce::<3, 2, true>(row, yr, tmp),
                (true, 3, 1) => hreduce::<3, 1, true>(row, yr, tmp),
                (true, 2, 2) => hreduce::<2, 2, true>(row, yr, tmp),
                (false, 3, 2) => hreduce::<3, 2, false>(row, yr, tmp),
                (false, 3, 1) => hreduce::<3, 1, false>(row, yr, tmp),
                _ => {
                    for (j, o) in yr.iter_mut().enumerate() {
                        let win = &row[j * self.sw..j * self.sw + self.kw];
                        *o = if max {
                            win.iter().fold(f32::MIN, |m, &v| if v > m { v } else { m })
                        } else {
                            sum(win)
                        };
                    }
                }
            }
            if !max {
                let rsize = (he - hs) as f32;
                for (j, o) in yr.iter_mut().enumerate() {
                    let ws = j * self.sw; // padded coordinates
                    let we = (ws + self.kw).min(w + 2 * pw);
                    *o /= rsize * (we - ws) as f32;
                }
            }
        }
    }
}

/// `y[j] = reduce(row[j*S .. j*S + K])` (max or sum) for every output of one row. Stride 1 runs
/// as K shifted contiguous passes; stride 2 first splits the row into its even and odd values
/// (in `tmp`) so that the window's values are again contiguous.
#[inline(always)]
fn hreduce<const K: usize, const S: usize, const MAX: bool>(
    row: &[f32],
    y: &mut [f32],
    tmp: &mut [f32],
) {
    let n = y.len();
    if n == 0 {
        return;
    }
    let op = |a: f32, b: f32| if MAX { mx(a, b) } else { a + b };
    if S == 1 {
        y.copy_from_slice(&row[..n]);
        for t in 1..K {
            y.iter_mut().zip(&row[t..t + n]).for_each(|(o, &v)| *o = op(*o, v));
        }
    } else if S == 2 && K <= 4 {
        // Windows of pairs: row[2j..2j+K] = e[j], o[j], e[j+1], o[j+1] (the first K of them).
        let pairs = n + (K - 1) / 2;
        let (e, rest) = tmp.split_at_mut(pairs);
        let o = &mut rest[..pairs];
        for ((c, e), o) in row[..2 * pairs].chunks_exact(2).zip(e.iter_mut()).zip(o.iter_mut()) {
            *e = c[0];
            *o = c[1];
        }
        let (e, o) = (&*e, &*o);
        y.iter_mut().zip(&e[..n]).zip(&o[..n]).for_each(|((y, &a), &b)| *y = op(a, b));
        if K >= 3 {
            y.iter_mut().zip(&e[1..n + 1]).for_each(|(y, &v)| *y = op(*y, v));
        }
        if K >= 4 {
            y.iter_mut().zip(&o[1..n + 1]).for_each(|(y, &v)| *y = op(*y, v));
        }
    } else {
        for (j, o) in y.iter_mut().enumerate() {
            let win = &row[j * S..j * S + K];
            *o = win.iter().skip(1).fold(win[0], |m, &v| op(m, v));
        }
    }
}

/// In place `a = max(a, b)` with f32::max (a select through memory became masked stores).
#[inline(always)]
fn vmax(a: &mut [f32], b: &[f32]) {
    a.iter_mut().zip(b).for_each(|(a, &b)| *a = a.max(b));
}

/// `out[i] = max(src[i - d], src[i], src[i + d])` over the neighbours that exist (`out` and `src`
/// of the same length).
#[inline(always)]
fn max3(out: &mut [f32], src: &[f32], d: usize) {
    let n = out.len().min(src.len());
    if n <= 2 * d {
        out[..n].copy_from_slice(&src[..n]);
        for i in 0..n {
            if i >= d {
                out[i] = out[i].max(src[i - d]);
            }
            if i + d < n {
                out[i] = out[i].max(src[i + d]);
            }
        }
        return;
    }
    out[d..n - d]
        .iter_mut()
        .zip(&src[..n - 2 * d])
        .zip(&src[d..n - d])
        .zip(&src[2 * d..n])
        .for_each(|(((o, &a), &b), &c)| *o = mx(mx(a, b), c));
    for i in (0..d).chain(n - d..n) {
        out[i] = if i >= d { src[i - d].max(src[i]) } else { src[i] };
        if i + d < n {
            out[i] = out[i].max(src[i + d]);
        }
    }
}

/// `max(a, b)` as one select on values (`vmaxps`; a select through memory became masked stores).
#[inline(always)]
fn mx(a: f32, b: f32) -> f32 {
    if b > a { b } else { a }
}

/// Sum in eight independent lanes (vectorisable), then the lanes left to right.
#[inline(always)]
fn sum(v: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let mut it = v.chunks_exact(8);
    for c in &mut it {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += x;
        }
    }
    let mut s = acc.iter().sum::<f32>();
    for &x in it.remainder() {
        s += x;
    }
    s
}

thread_local! {
    /// One input row of reductions per thread, grown once to the widest input seen.
    static ROW: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

#[cfg(target_arch = "x86_64")]
mod max3s2_avx512 {
    use std::arch::x86_64::*;

    /// One output row of 3x3/2 max pooling: `rows` (1 to 3 input rows of `w`) reduced 16
    /// columns at a time (`f32::MIN` past the row end), and `y[j] = max(v[2j], v[2j+1],
    /// v[2j+2])` gathered from those registers with two-register permutes (the reduced row never
    /// goes through memory: reloading it at odd offsets right after storing it stalled).
    ///
    /// # Safety
    /// AVX-512F is present; `y` points to `ow` writable floats and `2 * (ow - 1) + 1 < w`
    /// (every window starts inside the row).
    #[target_feature(enable = "avx512f")]
    pub unsafe fn row<'a>(
        mut rows: impl Iterator<Item = &'a [f32]>,
        w: usize,
        y: *mut f32,
        ow: usize,
    ) {
        let (Some(a), b, c) = (rows.next(), rows.next(), rows.next()) else { return };
        let min = _mm512_set1_ps(f32::MIN);
        // Columns 16i .. 16i + 16 of the reduced row.
        let vert = |i: usize| {
            let x0 = 16 * i;
            if x0 >= w {
                return min;
            }
            let n = (w - x0).min(16);
            let m: __mmask16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
            // SAFETY: lanes x0..x0+n of rows of w values.
            unsafe {
                let mut r = _mm512_mask_loadu_ps(min, m, a.as_ptr().add(x0));
                if let Some(b) = b {
                    r = _mm512_max_ps(r, _mm512_mask_loadu_ps(min, m, b.as_ptr().add(x0)));
                }
                if let Some(c) = c {
                    r = _mm512_max_ps(r, _mm512_mask_loadu_ps(min, m, c.as_ptr().add(x0)));
                }
                r
            }
        };
        let even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
        let odd = _mm512_set_epi32(31, 29, 27, 25, 23, 21, 19, 17, 15, 13, 11, 9, 7, 5, 3, 1);
        let mut lo = vert(0);
        let mut t = 0;
        while 16 * t < ow {
            let (mid, hi) = (vert(2 * t + 1), vert(2 * t + 2));
            // Columns 32t + 2 .. 32t + 34, for the third value of each window.
            let s0 = _mm512_castsi512_ps(_mm512_alignr_epi32::<2>(
                _mm512_castps_si512(mid),
                _mm512_castps_si512(lo),
            ));
            let s1 = _mm512_castsi512_ps(_mm512_alignr_epi32::<2>(
                _mm512_castps_si512(hi),
                _mm512_castps_si512(mid),
            ));
            let e = _mm512_permutex2var_ps(lo, even, mid);
            let o = _mm512_permutex2var_ps(lo, odd, mid);
            let e1 = _mm512_permutex2var_ps(s0, even, s1);
            let n = (ow - 16 * t).min(16);
            let m: __mmask16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
            // SAFETY: outputs 16t .. 16t + n of the row.
            unsafe {
                _mm512_mask_storeu_ps(y.add(16 * t), m, _mm512_max_ps(_mm512_max_ps(e, o), e1))
            };
            lo = hi;
            t += 1;
        }
    }
}
