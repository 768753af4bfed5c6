//! The lines of one velocity: for every place j, the running score of the straight line of
//! slope `v` that ends at (t, j), advanced by one frame of normalised distances at a time.
//!
//! The state is double-buffered (frame t − 1 read, frame t written, then swapped in by
//! [`Line::commit`], or not for a frame that is only looked at) so that the update is one
//! branch-free pass over the places in ascending order, in chunks of 16 places that the
//! compiler turns into vector instructions (AVX-512 or AVX2 where the CPU has them, through
//! `dejavu-simd`).

/// Each place's best line so far this frame: score, velocity, length, recent support.
pub(crate) struct Best<'a> {
    pub(crate) score: &'a mut [f32],
    pub(crate) velocity: &'a mut [f32],
    pub(crate) length: &'a mut [u32],
    pub(crate) recent: &'a mut [f32],
}

impl Best<'_> {
    /// Keeps line `(s, r, l)` of velocity `v` at place `j` if it beats the best so far (the
    /// first of equal lines wins, as in velocity order).
    #[inline(always)]
    fn keep(&mut self, j: usize, v: f32, s: f32, r: f32, l: u32) {
        let better = s < self.score[j];
        self.score[j] = if better { s } else { self.score[j] };
        self.velocity[j] = if better { v } else { self.velocity[j] };
        self.length[j] = if better { l } else { self.length[j] };
        self.recent[j] = if better { r } else { self.recent[j] };
    }
}

/// Longest line length kept (frames); longer lines report this.
const MAX_LENGTH: u32 = u16::MAX as u32;

/// Places per chunk of the vectorised update (one AVX-512 register of f32).
const W: usize = 16;

/// One line's update of one place, the same in the vectorised chunks and the remainder.
#[derive(Clone, Copy)]
struct Kernel {
    frac: f32,
    w_hi: f32,
    decay: f32,
    keep: f32,
    short: f32,
    fresh: f32,
}

impl Kernel {
    /// The new (score, recent support, length) of a line from its interpolated source at
    /// t − 1 and the place's z-score `z`.
    #[inline(always)]
    fn step(
        &self,
        s_lo: f32,
        s_hi: f32,
        r_lo: f32,
        r_hi: f32,
        l_src: u16,
        z: f32,
    ) -> (f32, f32, u32) {
        let s_prev = self.frac * s_lo + self.w_hi * s_hi;
        let r_prev = self.frac * r_lo + self.w_hi * r_hi;
        // All ones where the line goes on (its history is better than neutral), else 0.
        let go_on = mask(s_prev < 0.0);
        let s = self.decay * s_prev.min(0.0) + self.keep * z;
        let r = self.fresh * z + select(go_on, self.short * r_prev, 0.0);
        // Lengths saturate at u16::MAX (u16 state: a sixth less memory traffic than u32).
        let l = (u32::from(l_src).min(MAX_LENGTH - 1) & go_on) + 1;
        (s, r, l)
    }
}

/// All ones for true, 0 for false: the lane mask of a vector compare.
#[inline(always)]
fn mask(c: bool) -> u32 {
    0u32.wrapping_sub(u32::from(c))
}

/// `a` where `m` is all ones, else `b`, by bits (so that LLVM keeps it a vector blend rather
/// than turning it into a branch).
#[inline(always)]
fn select(m: u32, a: f32, b: f32) -> f32 {
    f32::from_bits((a.to_bits() & m) | (b.to_bits() & !m))
}

/// One chunk of `W` places: `src` = (s_lo, s_hi, r_lo, r_hi, z), `out` = (score, recent),
/// `best` = (score, velocity, recent). Arrays of a fixed length, so the loop is unrolled into
/// vector instructions.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn chunk(
    k: &Kernel,
    v: f32,
    src: [&[f32]; 5],
    l_src: &[u16],
    out: [&mut [f32]; 2],
    l_out: &mut [u16],
    best: [&mut [f32]; 3],
    b_len: &mut [u32],
) {
    // Copied into local arrays and back: locals alias nothing, so LLVM vectorises the loop
    // without the run-time overlap checks it would need for 13 slices (more than it allows).
    let [s_lo, s_hi, r_lo, r_hi, zs] = src.map(load::<f32>);
    let l_src = load::<u16>(l_src);
    let [mut bs, mut bv, mut br] = [&*best[0], &*best[1], &*best[2]].map(load::<f32>);
    let mut bl = load::<u32>(b_len);
    let (mut o_s, mut o_r, mut o_l) = ([0f32; W], [0f32; W], [0u16; W]);
    for i in 0..W {
        let (s, r, l) = k.step(s_lo[i], s_hi[i], r_lo[i], r_hi[i], l_src[i], zs[i]);
        o_s[i] = s;
        o_r[i] = r;
        o_l[i] = l as u16;
        let better = mask(s < bs[i]);
        bs[i] = select(better, s, bs[i]);
        bv[i] = select(better, v, bv[i]);
        bl[i] = (l & better) | (bl[i] & !better);
        br[i] = select(better, r, br[i]);
    }
    let [out_s, out_r] = out;
    out_s.copy_from_slice(&o_s);
    out_r.copy_from_slice(&o_r);
    l_out.copy_from_slice(&o_l);
    let [b_s, b_v, b_r] = best;
    b_s.copy_from_slice(&bs);
    b_v.copy_from_slice(&bv);
    b_r.copy_from_slice(&br);
    b_len.copy_from_slice(&bl);
}

/// A chunk's values as a local array.
#[inline(always)]
fn load<T: Copy>(x: &[T]) -> [T; W] {
    *<&[T; W]>::try_from(x).expect("a chunk is W long")
}

/// The running scores, recent supports and lengths of the lines of one velocity.
#[derive(Debug, Clone)]
pub(crate) struct Line {
    /// Places advanced per frame.
    pub(crate) velocity: f64,
    /// Frames elapsed over the frames committed (a frame after `e − 1` dropped ones counts
    /// `e`): which neighbour a line's length comes from (see [`Line::advance`]).
    travelled: u64,
    /// The frames elapsed of the frame advanced but not yet committed.
    pending: u64,
    pub(crate) score: Vec<f32>,
    pub(crate) recent: Vec<f32>,
    pub(crate) length: Vec<u16>,
    next_score: Vec<f32>,
    next_recent: Vec<f32>,
    next_length: Vec<u16>,
}

impl Line {
    pub(crate) fn new(velocity: f64) -> Self {
        Self {
            velocity,
            travelled: 0,
            pending: 0,
            score: Vec::new(),
            recent: Vec::new(),
            length: Vec::new(),
            next_score: Vec::new(),
            next_recent: Vec::new(),
            next_length: Vec::new(),
        }
    }

    /// Forgets every frame.
    pub(crate) fn clear(&mut self) {
        self.travelled = 0;
        self.score.clear();
        self.recent.clear();
        self.length.clear();
    }

    /// Advances the lines ending at places `0..z.len()` by the frame of z-scores `z`, which
    /// comes `elapsed` frames after the last one (1: the next frame; 2: one frame between them
    /// was dropped), so that a line moves `o = v · elapsed` places:
    ///
    /// `S[j] ← λ · min(0, S[j − o]) + (1 − λ) · z[j]` (λ = `decay`; `S[j − o]` linearly
    /// interpolated), the recent support likewise with `short`, and a line whose history is no
    /// better than neutral begins again (length 1). Its length goes on from one neighbour of the
    /// source: the lower one where the line's whole position (`v` times the frames elapsed
    /// since the first) moves one place more than `o`'s whole part (the lower on every 2nd frame
    /// at 0.5, on 7 of 8 at 0.875), so that the frames counted lie on a line of the velocity
    /// itself; always the same neighbour would count a line of the rounded velocity (a revisit
    /// at half speed, on a line of 0.5, restarting its count wherever a line of slope 1
    /// restarts). A place with no source at t − 1 (a new place, one less than o from the start,
    /// or one less than o past a segment's first place in `seams`: no line crosses into another
    /// segment) begins neutral. Each place's new line is offered to `best` in the same pass. The
    /// new lines are written beside the state, which [`Line::commit`] then replaces.
    #[inline(always)]
    pub(crate) fn advance(
        &mut self,
        z: &[f32],
        elapsed: u64,
        decay: f32,
        short: f32,
        seams: &[usize],
        best: &mut Best<'_>,
    ) {
        let n = z.len();
        let prev = self.score.len().min(n);
        self.pending = elapsed;
        let o = self.velocity * elapsed as f64;
        let (whole, frac) = (o.floor() as usize, (o - o.floor()) as f32);
        // Places whose source (both neighbours for a fractional velocity) held frame t − 1: from
        // `reach` past the start (and past each seam) up to `b`.
        let reach = if frac > 0.0 { whole + 1 } else { whole };
        let b = n.min(prev + whole);
        self.next_score.resize(n, 0.0);
        self.next_recent.resize(n, 0.0);
        self.next_length.resize(n, 0);
        let (keep, fresh) = (1.0 - decay, 1.0 - short);
        for j in (0..reach.min(n)).chain(b.max(reach).min(n)..n) {
            self.begin(j, z, keep, fresh, best);
        }
        // Carried places: [reach, b) less [s, s + reach) for each seam s, which begin afresh.
        let mut from = reach;
        for &s in seams.iter().filter(|&&s| s < b).chain(std::iter::once(&b)) {
            if from < s {
                self.carry((from, s), (whole, frac), z, decay, short, best);
            }
            let fresh_end = (s + reach).min(b);
            for j in s.max(from)..fresh_end {
                self.begin(j, z, keep, fresh, best);
            }
            from = from.max(fresh_end);
        }
    }

    /// A line begun at place `j` this frame, neutral before it.
    #[inline(always)]
    fn begin(&mut self, j: usize, z: &[f32], keep: f32, fresh: f32, best: &mut Best<'_>) {
        let (s, r) = (keep * z[j], fresh * z[j]);
        self.next_score[j] = s;
        self.next_recent[j] = r;
        self.next_length[j] = 1;
        best.keep(j, self.velocity as f32, s, r, 1);
    }

    /// The carried lines of places `a..b` (each place's source, both neighbours, held frame
    /// t − 1 in the same segment), their source `whole + frac` places back, in vectorised
    /// chunks.
    #[inline(always)]
    fn carry(
        &mut self,
        (a, b): (usize, usize),
        (whole, frac): (usize, f32),
        z: &[f32],
        decay: f32,
        short: f32,
        best: &mut Best<'_>,
    ) {
        let (keep, fresh) = (1.0 - decay, 1.0 - short);
        let v = self.velocity as f32;
        let len = b - a;
        let (hi, lo) = (a - whole, a - whole - usize::from(frac > 0.0));
        let (s_hi, s_lo) = (&self.score[hi..hi + len], &self.score[lo..lo + len]);
        let (r_hi, r_lo) = (&self.recent[hi..hi + len], &self.recent[lo..lo + len]);
        // The lower neighbour where the line's whole position moves one place more than `whole`.
        let (t, e) = (self.travelled as f64, self.pending as f64);
        let back = ((t + e) * self.velocity).floor() - (t * self.velocity).floor() > whole as f64;
        let src = if back { lo } else { hi };
        let l_src = &self.length[src..src + len];
        let zs = &z[a..b];
        let out_s = &mut self.next_score[a..b];
        let out_r = &mut self.next_recent[a..b];
        let out_l = &mut self.next_length[a..b];
        let bs = &mut best.score[a..b];
        let bv = &mut best.velocity[a..b];
        let bl = &mut best.length[a..b];
        let br = &mut best.recent[a..b];
        let k = Kernel { frac, w_hi: 1.0 - frac, decay, keep, short, fresh };
        // Fixed-width chunks of plain arrays, which LLVM vectorises (the same loop over 13
        // slices of one unknown length it leaves scalar), then the remainder one by one.
        let chunked = len / W * W;
        for c in (0..chunked).step_by(W) {
            let ch = c..c + W;
            chunk(
                &k,
                v,
                [
                    &s_lo[ch.clone()],
                    &s_hi[ch.clone()],
                    &r_lo[ch.clone()],
                    &r_hi[ch.clone()],
                    &zs[ch.clone()],
                ],
                &l_src[ch.clone()],
                [&mut out_s[ch.clone()], &mut out_r[ch.clone()]],
                &mut out_l[ch.clone()],
                [&mut bs[ch.clone()], &mut bv[ch.clone()], &mut br[ch.clone()]],
                &mut bl[ch],
            );
        }
        for i in chunked..len {
            let (s, r, l) = k.step(s_lo[i], s_hi[i], r_lo[i], r_hi[i], l_src[i], zs[i]);
            out_s[i] = s;
            out_r[i] = r;
            out_l[i] = l as u16;
            best.keep(a + i, v, s, r, l);
        }
    }

    /// Makes the frame [`Line::advance`] computed the lines' state (until then the state is
    /// still frame t − 1's: an advance that is not committed is a look at a frame only).
    pub(crate) fn commit(&mut self) {
        self.travelled += self.pending;
        std::mem::swap(&mut self.score, &mut self.next_score);
        std::mem::swap(&mut self.recent, &mut self.next_recent);
        std::mem::swap(&mut self.length, &mut self.next_length);
    }
}
