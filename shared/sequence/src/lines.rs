//! The lines of one velocity: for every place j, the running score of the straight line of
//! slope `v` that ends at (t, j), advanced by one frame of normalised distances at a time.
//!
//! The state is double-buffered (frame t − 1 read, frame t written) so that the update is one
//! branch-free pass over the places in ascending order, which the compiler vectorises.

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

/// The running scores, recent supports and lengths of the lines of one velocity.
#[derive(Debug, Clone)]
pub(crate) struct Line {
    /// Places advanced per frame.
    pub(crate) velocity: f64,
    /// Whole and fractional part of the velocity: the line through (t, j) came from
    /// position `j - whole - frac` at t − 1, interpolated between its two neighbours.
    whole: usize,
    frac: f32,
    pub(crate) score: Vec<f32>,
    pub(crate) recent: Vec<f32>,
    pub(crate) length: Vec<u32>,
    next_score: Vec<f32>,
    next_recent: Vec<f32>,
    next_length: Vec<u32>,
}

impl Line {
    pub(crate) fn new(velocity: f64) -> Self {
        Self {
            velocity,
            whole: velocity.floor() as usize,
            frac: (velocity - velocity.floor()) as f32,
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
        self.score.clear();
        self.recent.clear();
        self.length.clear();
    }

    /// Advances the lines ending at places `0..z.len()` by the frame of z-scores `z`:
    ///
    /// `S[j] ← λ · min(0, S[j − v]) + (1 − λ) · z[j]` (λ = `decay`; `S[j − v]` linearly
    /// interpolated), the recent support likewise with `short`, and a line whose history is no
    /// better than neutral begins again (length 1). A place with no source at t − 1 (a new
    /// place, or one less than v from the start) begins neutral. Each place's new line is
    /// offered to `best` in the same pass.
    pub(crate) fn advance(&mut self, z: &[f32], decay: f32, short: f32, best: &mut Best<'_>) {
        let n = z.len();
        let prev = self.score.len().min(n);
        let (whole, frac) = (self.whole, self.frac);
        // Places whose source (both neighbours for a fractional velocity) held frame t − 1.
        let a = if frac > 0.0 { whole + 1 } else { whole };
        let b = n.min(prev + whole);
        self.next_score.resize(n, 0.0);
        self.next_recent.resize(n, 0.0);
        self.next_length.resize(n, 0);
        let (keep, fresh) = (1.0 - decay, 1.0 - short);
        let v = self.velocity as f32;
        for j in (0..a.min(n)).chain(b.max(a).min(n)..n) {
            let (s, r) = (keep * z[j], fresh * z[j]);
            self.next_score[j] = s;
            self.next_recent[j] = r;
            self.next_length[j] = 1;
            best.keep(j, v, s, r, 1);
        }
        if a < b {
            let len = b - a;
            let (hi, lo) = (a - whole, a - whole - usize::from(frac > 0.0));
            let (s_hi, s_lo) = (&self.score[hi..hi + len], &self.score[lo..lo + len]);
            let (r_hi, r_lo) = (&self.recent[hi..hi + len], &self.recent[lo..lo + len]);
            let src = if frac >= 0.5 { lo } else { hi };
            let l_src = &self.length[src..src + len];
            let zs = &z[a..b];
            let out_s = &mut self.next_score[a..b];
            let out_r = &mut self.next_recent[a..b];
            let out_l = &mut self.next_length[a..b];
            let best = Best {
                score: &mut best.score[a..b],
                velocity: &mut best.velocity[a..b],
                length: &mut best.length[a..b],
                recent: &mut best.recent[a..b],
            };
            let w_hi = 1.0 - frac;
            // Equal lengths, stated, so that the loop has no bounds checks and vectorises.
            let (s_lo, r_lo, r_hi, l_src, zs) =
                (&s_lo[..len], &r_lo[..len], &r_hi[..len], &l_src[..len], &zs[..len]);
            let (out_s, out_r, out_l) = (&mut out_s[..len], &mut out_r[..len], &mut out_l[..len]);
            let (bs, bv) = (&mut best.score[..len], &mut best.velocity[..len]);
            let (bl, br) = (&mut best.length[..len], &mut best.recent[..len]);
            for i in 0..len {
                let s_prev = frac * s_lo[i] + w_hi * s_hi[i];
                let r_prev = frac * r_lo[i] + w_hi * r_hi[i];
                let zj = zs[i];
                let go_on = s_prev < 0.0;
                let s = decay * s_prev.min(0.0) + keep * zj;
                let r = fresh * zj + if go_on { short * r_prev } else { 0.0 };
                let l = if go_on { l_src[i].saturating_add(1) } else { 1 };
                out_s[i] = s;
                out_r[i] = r;
                out_l[i] = l;
                let better = s < bs[i];
                bs[i] = if better { s } else { bs[i] };
                bv[i] = if better { v } else { bv[i] };
                bl[i] = if better { l } else { bl[i] };
                br[i] = if better { r } else { br[i] };
            }
        }
        std::mem::swap(&mut self.score, &mut self.next_score);
        std::mem::swap(&mut self.recent, &mut self.next_recent);
        std::mem::swap(&mut self.length, &mut self.next_length);
    }
}
