//! Convolution, one image at a time, with groups: pointwise, implicit on a phase-split grid
//! (`Grid`), or im2col, into our kernel or the `gemm` crate (`docs/algorithms/cpu-engine.md`).
//!
//! For image `x` (`C_in x H x W`) and group `g`, the group's input channels are unrolled into a
//! `K x N` column matrix (`K = C_in/groups * kh * kw`, `N = OH * OW`; row `(c, ki, kj)`, column
//! `(oh, ow)`), and the group's output is `W_g (C_out/groups x K) * col`. A 1x1 convolution with
//! stride 1 and no padding needs no unrolling: the input already is the column matrix.
//! With AVX-512 the product is our own kernel ([`super::matmul`]: weights packed once, im2col
//! written straight into its column blocks, bias and activation applied before the one store);
//! otherwise the `gemm` crate, with bias and activation in one pass over the output afterwards.

use std::sync::OnceLock;

use dejavu_net::{ConvParams, Shape};
use gemm::Parallelism;

use super::matmul::{self, NR};

/// A convolution ready to run: weights as `[C_out, K]` rows (BatchNorm/Scale possibly folded in).
#[derive(Clone, Debug)]
pub struct ConvKernel {
    /// The layer's parameters (kernel, stride, padding, groups).
    pub p: ConvParams,
    /// Input shape of one image.
    pub input: Shape,
    /// Output shape of one image.
    pub output: Shape,
    /// `[num_output, c_in / group * kh * kw]`, row-major.
    pub weights: Vec<f32>,
    /// Per output channel; zeros when the layer has no bias.
    pub bias: Vec<f32>,
    /// Fused activation: `None`, or a ReLU with this negative slope (0 for plain ReLU).
    pub relu: Option<f32>,
    /// `weights` packed for [`matmul`], group after group; made on the first run (after the
    /// planner has folded BatchNorm/Scale into `weights`).
    pub packed: OnceLock<Vec<f32>>,
}

impl ConvKernel {
    /// A convolution with these weights (`[num_output, c_in / group * kh * kw]`) and bias.
    pub fn new(
        p: ConvParams,
        input: Shape,
        output: Shape,
        weights: Vec<f32>,
        bias: Vec<f32>,
    ) -> Self {
        Self { p, input, output, weights, bias, relu: None, packed: OnceLock::new() }
    }

    /// The packed weights of group `g` (see [`Self::packed`]).
    fn packed_group(&self, g: usize) -> &[f32] {
        let (cout_g, k) = (self.output.c / self.p.group, self.k());
        let all = self.packed.get_or_init(|| {
            let mut v = Vec::with_capacity(self.p.group * matmul::packed_len(cout_g, k));
            for g in 0..self.p.group {
                v.extend(matmul::pack(&self.weights[g * cout_g * k..], cout_g, k, k));
            }
            v
        });
        let len = matmul::packed_len(cout_g, k);
        &all[g * len..(g + 1) * len]
    }

    /// Rows of the column matrix of one group.
    pub fn k(&self) -> usize {
        self.input.c / self.p.group * self.p.kernel_h * self.p.kernel_w
    }
    /// Columns of the column matrix (output pixels).
    pub fn n(&self) -> usize {
        self.output.h * self.output.w
    }
    /// Whether the input can be used as the column matrix directly.
    pub fn is_pointwise(&self) -> bool {
        let p = &self.p;
        p.kernel_h == 1
            && p.kernel_w == 1
            && p.stride_h == 1
            && p.stride_w == 1
            && p.pad_h == 0
            && p.pad_w == 0
    }
    /// Multiply-adds times two, per image.
    pub fn flops(&self) -> u64 {
        2 * (self.output.c * self.k() * self.n()) as u64
    }

    /// The implicit path's grid (see [`Grid`]), where it applies: our kernel is available,
    /// the convolution is not pointwise and the grid rows are wide enough.
    fn grid(&self, own: bool) -> Option<Grid> {
        let p = &self.p;
        if !own || self.is_pointwise() {
            return None;
        }
        let (sh, sw) = (p.stride_h.max(1), p.stride_w.max(1));
        let wg =
            (self.input.w + 2 * p.pad_w).div_ceil(sw).max(self.output.w + (p.kernel_w - 1) / sw);
        (wg >= matmul::GRID_MIN_WIDTH).then_some(Grid { sh, sw, wg, halo: (p.kernel_h - 1) / sh })
    }

    /// Scratch floats one image needs when run on up to `threads` threads (0 for pointwise
    /// convolutions): the column matrix (the `gemm` crate path) or the prepared input of every
    /// band (our kernel).
    pub fn scratch_len(&self, threads: usize) -> usize {
        if self.is_pointwise() {
            return 0;
        }
        let cols = self.k() * self.n();
        match self.grid(true) {
            Some(g) => {
                let t = threads.max(1);
                cols.max(g.len(self.input.c, self.output.h))
                    .max(t * g.len(self.input.c, self.output.h.div_ceil(t)))
            }
            None => cols,
        }
    }

    /// Runs one image: `x` is `C_in*H*W`, `y` is `C_out*OH*OW`, `scratch` at least
    /// `scratch_len(threads)`. With `threads > 1` (on the current rayon pool) the output rows are
    /// split into `threads` bands, each prepared and multiplied on its own thread (or, for outputs
    /// of few rows or columns, the output channels are split).
    pub fn run(&self, x: &[f32], y: &mut [f32], scratch: &mut [f32], threads: usize) {
        let (oh, ow) = (self.output.h, self.output.w);
        let n = self.n();
        assert!(
            x.len() >= self.input.len()
                && y.len() >= self.output.len()
                && scratch.len() >= self.scratch_len(threads),
            "conv: buffer too short"
        );
        let own = matmul::available();
        if own {
            self.packed_group(0);
        }
        let grid = self.grid(own);
        let yp = SendPtr(y.as_mut_ptr());
        if threads <= 1 {
            // SAFETY: one band covering the whole output; scratch holds scratch_len(1).
            unsafe { self.band(x, &yp, scratch, 0, oh, own, grid.as_ref()) };
        } else if oh >= 2 * threads
            && !(n < if own { BAND_MIN_COLS_OWN } else { BAND_MIN_COLS } * threads
                && self.output.c / self.p.group >= 16 * threads)
        {
            let rows = oh.div_ceil(threads);
            let parts = oh.div_ceil(rows);
            let chunk = match &grid {
                _ if self.is_pointwise() => 0,
                Some(g) => g.len(self.input.c, rows),
                None => self.k() * rows * ow,
            };
            let grid = grid.as_ref();
            let total = scratch.len();
            let (sp, yp) = (SendPtr(scratch.as_mut_ptr()), &yp);
            let sp = &sp;
            super::spin::for_parts(parts, |part| {
                let r0 = part * rows;
                let r1 = (r0 + rows).min(oh);
                // SAFETY: bands write disjoint output columns [r0*OW, r1*OW) of every channel
                // and use disjoint chunks of scratch, large enough for their rows (the last
                // band, maybe shorter, gets what is left: scratch_len covers its rows).
                unsafe {
                    let off = (part * chunk).min(total);
                    let mine =
                        std::slice::from_raw_parts_mut(sp.0.add(off), chunk.min(total - off));
                    self.band(x, yp, mine, r0, r1, own, grid);
                }
            });
        } else {
            // Few output rows or columns: unroll (or prepare) once, input channels split across
            // the threads, then split the output channels of each group.
            let groups = self.p.group;
            let cin_g = self.input.c / groups;
            let cout_g = self.output.c / groups;
            let k = self.k();
            let in_plane = self.input.h * self.input.w;
            let offs = grid.as_ref().map(|g| g.offsets(&self.p, cin_g, oh));
            if let Some(g) = &grid {
                let per_c = g.len(self.input.c, oh) / self.input.c.max(1);
                let ch_per = self.input.c.div_ceil(threads).max(1);
                super::spin::for_chunks(
                    &mut scratch[..g.len(self.input.c, oh)],
                    ch_per * per_c,
                    |part, cs| {
                        let c0 = part * ch_per;
                        let chans = (cs.len() / per_c).min(self.input.c - c0);
                        g.prepare(
                            &x[c0 * in_plane..(c0 + chans) * in_plane],
                            chans,
                            self.input,
                            &self.p,
                            0,
                            oh,
                            cs,
                        );
                    },
                );
            }
            for g in 0..groups {
                let xg = &x[g * cin_g * in_plane..(g + 1) * cin_g * in_plane];
                let col: &[f32] = match &grid {
                    _ if self.is_pointwise() => xg,
                    Some(gr) => {
                        let per_c = gr.len(self.input.c, oh) / self.input.c.max(1);
                        &scratch[g * cin_g * per_c..]
                    }
                    None => {
                        let taps = self.p.kernel_h * self.p.kernel_w;
                        let ch_per = cin_g.div_ceil(threads).max(1);
                        super::spin::for_chunks(
                            &mut scratch[..k * n],
                            ch_per * taps * n,
                            |part, cs| {
                                let c0 = part * ch_per;
                                let chans = cs.len() / (taps * n);
                                im2col(
                                    &xg[c0 * in_plane..(c0 + chans) * in_plane],
                                    chans,
                                    self.input,
                                    &self.p,
                                    self.output,
                                    cs,
                                    n,
                                    0,
                                    oh,
                                );
                            },
                        );
                        &scratch[..k * n]
                    }
                };
                // Whole weight panels per part for our kernel.
                let per = if own {
                    cout_g.div_ceil(threads).next_multiple_of(matmul::MR)
                } else {
                    cout_g.div_ceil(threads).max(1)
                };
                let (yp, offs, grid) = (&yp, offs.as_deref(), grid.as_ref());
                super::spin::for_parts(cout_g.div_ceil(per), |part| {
                    let o0 = part * per;
                    let o1 = (o0 + per).min(cout_g);
                    let co = g * cout_g + o0;
                    // SAFETY: parts write disjoint output channels of y (asserted length); the
                    // packed panels of rows o0.. start at o0 * k (o0 a multiple of MR); the
                    // prepared input holds every tap of every grid position (Grid::len).
                    unsafe {
                        let dst = yp.0.add(co * n);
                        let bias = &self.bias[co..g * cout_g + o1];
                        if own {
                            let ap = self.packed_group(g).as_ptr().add(o0 * k);
                            match (grid, offs) {
                                (Some(gr), Some(offs)) => matmul::conv_grid(
                                    o1 - o0,
                                    k,
                                    ap,
                                    col.as_ptr(),
                                    offs,
                                    gr.npos(oh, ow),
                                    gr.wg,
                                    ow,
                                    dst,
                                    n,
                                    bias,
                                    self.relu,
                                ),
                                _ => matmul::matmul_bias_act(
                                    o1 - o0,
                                    n,
                                    k,
                                    ap,
                                    col.as_ptr(),
                                    n,
                                    dst,
                                    n,
                                    bias,
                                    self.relu,
                                ),
                            }
                        } else {
                            matmul_raw(
                                o1 - o0,
                                n,
                                k,
                                self.weights.as_ptr().add(co * k),
                                k,
                                col.as_ptr(),
                                n,
                                dst,
                                n,
                            );
                            let ys = std::slice::from_raw_parts_mut(dst, (o1 - o0) * n);
                            bias_act(ys, n, bias, self.relu);
                        }
                    }
                });
            }
        }
    }

    /// Computes output rows `[r0, r1)` of every channel.
    ///
    /// # Safety
    /// `y` points to `C_out * OH * OW` writable floats and no other thread writes these rows;
    /// `scratch` holds at least `grid.len(C_in, r1 - r0)` floats with a grid, else
    /// `K * (r1 - r0) * OW` (unless pointwise); `own` only where [`matmul::available`].
    #[allow(clippy::too_many_arguments)]
    unsafe fn band(
        &self,
        x: &[f32],
        y: &SendPtr,
        scratch: &mut [f32],
        r0: usize,
        r1: usize,
        own: bool,
        grid: Option<&Grid>,
    ) {
        let n = self.n();
        let ow = self.output.w;
        if let Some(g) = grid {
            let rows = r1 - r0;
            let groups = self.p.group;
            let (cin_g, cout_g) = (self.input.c / groups, self.output.c / groups);
            let len = g.len(self.input.c, rows);
            g.prepare(x, self.input.c, self.input, &self.p, r0, r1, &mut scratch[..len]);
            let offs = g.offsets(&self.p, cin_g, rows);
            let per_c = len / self.input.c.max(1);
            for gi in 0..groups {
                let co = gi * cout_g;
                // SAFETY: rows [r0, r1) of channels co..co+cout_g (the caller's contract); the
                // prepared input holds every tap of every grid position (Grid::len).
                unsafe {
                    let b = scratch.as_ptr().add(gi * cin_g * per_c);
                    matmul::conv_grid(
                        cout_g,
                        self.k(),
                        self.packed_group(gi).as_ptr(),
                        b,
                        &offs,
                        g.npos(rows, ow),
                        g.wg,
                        ow,
                        y.0.add(co * n + r0 * ow),
                        n,
                        &self.bias[co..co + cout_g],
                        self.relu,
                    );
                }
            }
            return;
        }
        let k = self.k();
        // Tiles of output rows whose column matrix (K x cols) stays in L2 next to its output
        // tile: unrolled, multiplied and biased while still in cache.
        let rows = (TILE_FLOATS / (k * ow).max(1))
            .max(TILE_MIN_COLS.div_ceil(ow.max(1)))
            .clamp(1, (r1 - r0).max(1));
        let mut t0 = r0;
        while t0 < r1 {
            let t1 = (t0 + rows).min(r1);
            // SAFETY: the caller's contract, restricted to rows [t0, t1).
            unsafe { self.tile(x, y, scratch, t0, t1, own) };
            t0 = t1;
        }
    }

    /// One tile of output rows `[r0, r1)` (see [`Self::band`]; no grid).
    ///
    /// # Safety
    /// As for [`Self::band`].
    unsafe fn tile(
        &self,
        x: &[f32],
        y: &SendPtr,
        scratch: &mut [f32],
        r0: usize,
        r1: usize,
        own: bool,
    ) {
        let groups = self.p.group;
        let cin_g = self.input.c / groups;
        let cout_g = self.output.c / groups;
        let k = self.k();
        let n = self.n();
        let ow = self.output.w;
        let (c0, cols) = (r0 * ow, (r1 - r0) * ow);
        let in_plane = self.input.h * self.input.w;
        for g in 0..groups {
            let xg = &x[g * cin_g * in_plane..(g + 1) * cin_g * in_plane];
            let (col, ldb) = if self.is_pointwise() {
                (&xg[c0..], n)
            } else {
                im2col(
                    xg,
                    cin_g,
                    self.input,
                    &self.p,
                    self.output,
                    &mut scratch[..k * cols],
                    cols,
                    r0,
                    r1,
                );
                (&scratch[..k * cols], cols)
            };
            let co = g * cout_g;
            let bias = &self.bias[co..co + cout_g];
            // SAFETY: rows co..co+cout_g, columns c0..c0+cols of y (the caller's contract).
            unsafe {
                let dst = y.0.add(co * n + c0);
                if own {
                    matmul::matmul_bias_act(
                        cout_g,
                        cols,
                        k,
                        self.packed_group(g).as_ptr(),
                        col.as_ptr(),
                        ldb,
                        dst,
                        n,
                        bias,
                        self.relu,
                    );
                } else {
                    matmul_raw(
                        cout_g,
                        cols,
                        k,
                        self.weights.as_ptr().add(co * k),
                        k,
                        col.as_ptr(),
                        ldb,
                        dst,
                        n,
                    );
                    for o in 0..cout_g {
                        let row = std::slice::from_raw_parts_mut(dst.add(o * n), cols);
                        bias_act(row, cols, &bias[o..o + 1], self.relu);
                    }
                }
            }
        }
    }
}

/// The input of a convolution prepared for [`matmul::conv_grid`]: zero-padded and split into
/// its stride phases, so that every kernel tap reads the same positions of a grid at a fixed
/// offset. Input channel `c`, row phase `pr`, column phase `pc` is a plane of `rows + halo`
/// rows of `wg` values, `plane[t][u] = padded[(r0 + t) * sh + pr][u * sw + pc]`; grid position
/// `p` is output pixel `(r0 + p / wg, p % wg)`, and tap `(c, ki, kj)` reads it at
/// `plane(c, ki % sh, kj % sw)[ki / sh][kj / sw + p]` (the rows run on into the next: the
/// positions `p % wg >= OW` are garbage, dropped at the store). Stride 1 is plain zero padding.
#[derive(Clone, Copy, Debug)]
struct Grid {
    sh: usize,
    sw: usize,
    /// Grid row width (>= OW + (kw - 1) / sw).
    wg: usize,
    /// Extra phase rows a band reads below its own: (kh - 1) / sh.
    halo: usize,
}

impl Grid {
    /// Floats of one prepared plane for `rows` output rows.
    fn plane(&self, rows: usize) -> usize {
        (rows + self.halo) * self.wg
    }

    /// Floats the prepared input of `channels` channels for `rows` output rows takes, with
    /// room after each channel's last plane for the garbage reads of the last grid block.
    fn len(&self, channels: usize, rows: usize) -> usize {
        channels * self.per_channel(rows)
    }

    fn per_channel(&self, rows: usize) -> usize {
        self.sh * self.sw * self.plane(rows) + NR + self.wg
    }

    /// Grid positions of `rows` output rows (the last row's garbage excluded).
    fn npos(&self, rows: usize, ow: usize) -> usize {
        rows.saturating_sub(1) * self.wg + ow
    }

    /// Tap offsets `(c, ki, kj)` in weight order for `channels` channels of a prepared band of
    /// `rows` output rows.
    fn offsets(&self, p: &ConvParams, channels: usize, rows: usize) -> Vec<usize> {
        let (pl, pc) = (self.plane(rows), self.per_channel(rows));
        let mut v = Vec::with_capacity(channels * p.kernel_h * p.kernel_w);
        for c in 0..channels {
            for ki in 0..p.kernel_h {
                for kj in 0..p.kernel_w {
                    v.push(
                        c * pc
                            + ((ki % self.sh) * self.sw + kj % self.sw) * pl
                            + (ki / self.sh) * self.wg
                            + kj / self.sw,
                    );
                }
            }
        }
        v
    }

    /// Prepares `channels` channels of `x` for output rows `[r0, r1)` into `out`
    /// (`len(channels, r1 - r0)` floats).
    #[allow(clippy::too_many_arguments)]
    fn prepare(
        &self,
        x: &[f32],
        channels: usize,
        input: Shape,
        p: &ConvParams,
        r0: usize,
        r1: usize,
        out: &mut [f32],
    ) {
        super::simd::simd(
            #[inline(always)]
            || {
                let (h, w) = (input.h, input.w);
                let (sh, sw, wg) = (self.sh, self.sw, self.wg);
                let rows = r1 - r0 + self.halo;
                let (pl, pcl) = (self.plane(r1 - r0), self.per_channel(r1 - r0));
                for c in 0..channels {
                    let xs = &x[c * h * w..(c + 1) * h * w];
                    let oc = &mut out[c * pcl..(c + 1) * pcl];
                    for pr in 0..sh {
                        for pc in 0..sw {
                            let plane = &mut oc[(pr * sw + pc) * pl..(pr * sw + pc + 1) * pl];
                            // Grid columns u whose input column u*sw + pc - pad_w lies in 0..w.
                            let ulo = p.pad_w.saturating_sub(pc).div_ceil(sw).min(wg);
                            let uhi = (w + p.pad_w).saturating_sub(pc).div_ceil(sw).clamp(ulo, wg);
                            for (t, dst) in plane.chunks_exact_mut(wg).enumerate().take(rows) {
                                let yy = ((r0 + t) * sh + pr) as isize - p.pad_h as isize;
                                if yy < 0 || yy >= h as isize {
                                    dst.fill(0.0);
                                    continue;
                                }
                                let src = &xs[yy as usize * w..(yy as usize + 1) * w];
                                dst[..ulo].fill(0.0);
                                dst[uhi..].fill(0.0);
                                let x0 = ulo * sw + pc - p.pad_w;
                                let cnt = uhi - ulo;
                                if sw == 1 {
                                    dst[ulo..uhi].copy_from_slice(&src[x0..x0 + cnt]);
                                } else if sw == 2 && cnt > 0 {
                                    // Pairs: vectorised as shuffles (a step_by iterator is not).
                                    let (d, sr) = (&mut dst[ulo..uhi], &src[x0..x0 + 2 * cnt - 1]);
                                    for (d, pair) in d.iter_mut().zip(sr.chunks_exact(2)) {
                                        *d = pair[0];
                                    }
                                    d[cnt - 1] = sr[2 * cnt - 2];
                                } else {
                                    for (d, s) in
                                        dst[ulo..uhi].iter_mut().zip(src[x0..].iter().step_by(sw))
                                    {
                                        *d = *s;
                                    }
                                }
                            }
                        }
                    }
                    oc[sh * sw * pl..].fill(0.0);
                }
            },
        )
    }
}

/// With fewer output columns per thread than this (13x13 maps: 169 columns), a batch-1
/// convolution splits its output channels across the threads instead of its output rows: each
/// thread then reads half the weights instead of all of them, and keeps every column.
const BAND_MIN_COLS: usize = 448;
/// [`BAND_MIN_COLS`] for our kernel, which loses little on narrow bands (28x28 maps split in
/// two: 392 columns each; 14x14 maps split their channels).
const BAND_MIN_COLS_OWN: usize = 256;

/// Floats of column matrix per tile (512 KiB): small enough to stay in L2 with its output.
const TILE_FLOATS: usize = 128 * 1024;
/// Fewest output columns per tile (narrower GEMMs lose more to their edges than cache gains).
const TILE_MIN_COLS: usize = 512;

struct SendPtr(*mut f32);
// SAFETY: only used to hand disjoint parts of one output to scoped worker threads.
unsafe impl Sync for SendPtr {}
// SAFETY: the same: disjoint parts only, each written by one thread.
unsafe impl Send for SendPtr {}

/// `c (m x n, row stride ldc) = a (m x k, stride lda) * b (k x n, stride ldb)`, single-threaded.
///
/// # Safety
/// The three matrices must lie in valid memory for these sizes and strides; `c` must not alias
/// `a` or `b`, and no other thread may access `c`'s elements meanwhile.
#[allow(clippy::too_many_arguments)]
pub unsafe fn matmul_raw(
    m: usize,
    n: usize,
    k: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
) {
    // SAFETY: forwarded from the caller.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c,
            1,
            ldc as isize,
            false,
            a,
            1,
            lda as isize,
            b,
            1,
            ldb as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            Parallelism::None,
        );
    }
}

/// Adds a per-channel bias to `y` (channels of `plane` values) and applies an optional
/// (leaky) ReLU, in one pass.
pub fn bias_act(y: &mut [f32], plane: usize, bias: &[f32], relu: Option<f32>) {
    super::simd::simd(
        #[inline(always)]
        || {
            for (ch, b) in y.chunks_exact_mut(plane).zip(bias) {
                let b = *b;
                match relu {
                    None => ch.iter_mut().for_each(|v| *v += b),
                    Some(0.0) => ch.iter_mut().for_each(|v| *v = (*v + b).max(0.0)),
                    Some(s) => ch.iter_mut().for_each(|v| {
                        let t = *v + b;
                        *v = if t > 0.0 { t } else { t * s };
                    }),
                }
            }
        },
    )
}

/// Unrolls `channels` input planes into the `K x N` column matrix `col`.
///
/// Only output rows `[r0, r1)` are unrolled, into a matrix of `ldc` columns (`(r1 - r0) * OW`
/// for a band, `N` for the whole image).
#[allow(clippy::too_many_arguments)]
pub fn im2col(
    x: &[f32],
    channels: usize,
    input: Shape,
    p: &ConvParams,
    output: Shape,
    col: &mut [f32],
    ldc: usize,
    r0: usize,
    r1: usize,
) {
    super::simd::simd(
        #[inline(always)]
        || im2col_impl(x, channels, input, p, output, col, ldc, r0, r1),
    )
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn im2col_impl(
    x: &[f32],
    channels: usize,
    input: Shape,
    p: &ConvParams,
    output: Shape,
    col: &mut [f32],
    ldc: usize,
    r0: usize,
    r1: usize,
) {
    if p.stride_w > 1 {
        PHASES.with(|buf| {
            let mut buf = buf.borrow_mut();
            let need = input.w.div_ceil(p.stride_w) * p.stride_w;
            if buf.len() < need {
                buf.resize(need, 0.0);
            }
            im2col_strided(x, channels, input, p, output, col, ldc, r0, r1, &mut buf[..need]);
        });
        return;
    }
    if p.stride_h == 1 && output.w == input.w {
        im2col_same(x, channels, input, p, col, ldc, r0, r1);
        return;
    }
    let (h, w) = (input.h as isize, input.w as isize);
    let ow = output.w;
    let (sh, sw) = (p.stride_h as isize, p.stride_w as isize);
    let (ph, pw) = (p.pad_h as isize, p.pad_w as isize);
    let n = ldc;
    let mut row = 0;
    for c in 0..channels {
        let plane = &x[c * input.h * input.w..(c + 1) * input.h * input.w];
        for ki in 0..p.kernel_h as isize {
            for kj in 0..p.kernel_w as isize {
                let dst = &mut col[row * n..(row + 1) * n];
                row += 1;
                let (lo, hi) = valid_cols(kj - pw, sw, w, ow);
                for o in r0..r1 {
                    let ih = o as isize * sh - ph + ki;
                    let d = &mut dst[(o - r0) * ow..(o - r0 + 1) * ow];
                    if ih < 0 || ih >= h {
                        d.fill(0.0);
                        continue;
                    }
                    let src = &plane[ih as usize * input.w..(ih as usize + 1) * input.w];
                    d[..lo].fill(0.0);
                    d[hi..].fill(0.0);
                    let s = (lo as isize - pw + kj) as usize;
                    d[lo..hi].copy_from_slice(&src[s..s + (hi - lo)]);
                }
            }
        }
    }
}

/// im2col for stride 1 with output rows as wide as input rows ("same" convolutions): output
/// row `o` reads input row `o - pad + ki`, so for one kernel tap `(ki, kj)` the rows of the
/// tile are one contiguous copy of the input plane at a fixed offset. The copy puts the
/// neighbouring row's values into the `pad` columns at each row end; those are zeroed after.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn im2col_same(
    x: &[f32],
    channels: usize,
    input: Shape,
    p: &ConvParams,
    col: &mut [f32],
    ldc: usize,
    r0: usize,
    r1: usize,
) {
    let (h, w) = (input.h, input.w);
    let plane = h * w;
    let (ph, pw) = (p.pad_h as isize, p.pad_w as isize);
    let mut row = 0;
    for c in 0..channels {
        let xs = &x[c * plane..(c + 1) * plane];
        for ki in 0..p.kernel_h as isize {
            // Output rows of the tile whose input row exists: [o0, o1).
            let o0 = ((ph - ki).max(0) as usize).clamp(r0, r1);
            let o1 = ((h as isize + ph - ki).max(0) as usize).clamp(o0, r1);
            for kj in 0..p.kernel_w as isize {
                let dst = &mut col[row * ldc..row * ldc + (r1 - r0) * w];
                row += 1;
                dst[..(o0 - r0) * w].fill(0.0);
                dst[(o1 - r0) * w..].fill(0.0);
                if o1 > o0 {
                    // dst[(o - r0) * w + j] = xs[(o - ph + ki) * w + j - pw + kj]
                    let shift = (o0 as isize - ph + ki) * w as isize - pw + kj; // source of dst index (o0 - r0) * w
                    let (d0, d1) = ((o0 - r0) * w, (o1 - r0) * w);
                    // Clip to the plane; the clipped values are row-end columns, zeroed below.
                    let skip = (-shift).max(0) as usize;
                    let end = (d1 - d0).min((plane as isize - shift).max(0) as usize);
                    if end > skip {
                        let s0 = (shift + skip as isize) as usize;
                        dst[d0 + skip..d0 + end].copy_from_slice(&xs[s0..s0 + (end - skip)]);
                    }
                    dst[d0..d0 + skip.min(d1 - d0)].fill(0.0);
                    dst[d0 + end.max(skip)..d1].fill(0.0);
                    let (lo, hi) = valid_cols(kj - pw, 1, w as isize, w);
                    if lo > 0 || hi < w {
                        for r in dst[d0..d1].chunks_exact_mut(w) {
                            r[..lo].fill(0.0);
                            r[hi..].fill(0.0);
                        }
                    }
                }
            }
        }
    }
}

/// Output columns `[lo, hi)` whose input column `o * sw + q` lies inside `0..w`.
#[inline(always)]
fn valid_cols(q: isize, sw: isize, w: isize, ow: usize) -> (usize, usize) {
    let lo = if q < 0 { ((-q + sw - 1) / sw) as usize } else { 0 };
    let hi = ((w - q + sw - 1) / sw).clamp(0, ow as isize) as usize;
    (lo.min(hi), hi)
}

/// im2col for a horizontal stride `s > 1`: each input row is split once into its `s` phases
/// (`phase[p][t] = row[t*s + p]`), after which every kernel column `kj` is a contiguous copy
/// from one phase (`iw = o*s + kj - pad`, phase `(kj - pad) mod s`, offset `(kj - pad) div s`).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn im2col_strided(
    x: &[f32],
    channels: usize,
    input: Shape,
    p: &ConvParams,
    output: Shape,
    col: &mut [f32],
    ldc: usize,
    r0: usize,
    r1: usize,
    phases: &mut [f32],
) {
    let (h, w) = (input.h as isize, input.w as isize);
    let ow = output.w;
    let (sh, sw) = (p.stride_h as isize, p.stride_w as isize);
    let (ph, pw) = (p.pad_h as isize, p.pad_w as isize);
    let s = p.stride_w;
    let plen = input.w.div_ceil(s);
    let (kh, kw) = (p.kernel_h, p.kernel_w);
    for c in 0..channels {
        let plane = &x[c * input.h * input.w..(c + 1) * input.h * input.w];
        for ki in 0..kh {
            let row0 = (c * kh + ki) * kw;
            for o in r0..r1 {
                let ih = o as isize * sh - ph + ki as isize;
                let at = (o - r0) * ow;
                if ih < 0 || ih >= h {
                    for kj in 0..kw {
                        col[(row0 + kj) * ldc + at..(row0 + kj) * ldc + at + ow].fill(0.0);
                    }
                    continue;
                }
                let src = &plane[ih as usize * input.w..(ih as usize + 1) * input.w];
                for (t, chunk) in src.chunks(s).enumerate() {
                    for (ph_i, &v) in chunk.iter().enumerate() {
                        phases[ph_i * plen + t] = v;
                    }
                }
                for kj in 0..kw {
                    let q = kj as isize - pw;
                    let (lo, hi) = valid_cols(q, sw, w, ow);
                    let d = &mut col[(row0 + kj) * ldc + at..(row0 + kj) * ldc + at + ow];
                    d[..lo].fill(0.0);
                    d[hi..].fill(0.0);
                    let (phase, shift) = (q.rem_euclid(sw) as usize, q.div_euclid(sw));
                    let t0 = (lo as isize + shift) as usize;
                    d[lo..hi]
                        .copy_from_slice(&phases[phase * plen + t0..phase * plen + t0 + (hi - lo)]);
                }
            }
        }
    }
}

thread_local! {
    /// One input row split into its stride phases (strided im2col), per thread.
    static PHASES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}
