//! The sparse matcher's sample of the map: a few windows of consecutive places, stratified over
//! the map, that carry a line for every place and velocity ([`Windows`]). Every place of a
//! window is scored exactly every frame, and its lines move as the hypotheses do
//! (`crate::hypotheses`: along their own path, a fractional position rounded to its place), so
//! a window's places score as the hypotheses would if every place were a candidate (less the
//! history of lines that entered the window from its left, which the first places of a window
//! lack). The windows' distances normalise the frame, and their places are the decision's
//! sample of the null: a decision compares the best line with them as the dense matcher
//! compares it with every place, and with lines of the same kind as the best.

use crate::params::Params;
use crate::segments::Segments;

/// Windows of the sample.
pub(crate) const WINDOWS: usize = 4;
/// Places per window.
pub(crate) const WINDOW: usize = 512;
/// A window placed anew carries no history: it joins the null's sample after this many
/// lengths of frames (`λ^{3L} = e^{-3}`: 5 % of a line's weight lies further back).
const WARM_LENGTHS: u64 = 3;

/// A small deterministic generator (SplitMix64): the samples are the same on every run.
#[derive(Debug, Clone)]
pub(crate) struct SplitMix(u64);

impl SplitMix {
    pub(crate) fn new(seed: u64) -> Self {
        Self(seed)
    }

    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// A number in `0..n` (`n > 0`; the modulo's bias is below 2^-40 for the sizes here).
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// Longest line length kept (frames), as the dense matcher's u16 state.
const MAX_LENGTH: u32 = u16::MAX as u32;

/// One line of a window: as a hypothesis (`crate::hypotheses`), its position (from the
/// window's start: below 512 + 16, exact in f32 for velocities that are multiples of 2^-10),
/// score, recent support and length (0: no line).
#[derive(Debug, Clone, Copy)]
struct Slot {
    pos: f32,
    score: f32,
    recent: f32,
    length: u32,
}

const EMPTY: Slot = Slot { pos: 0.0, score: f32::INFINITY, recent: 0.0, length: 0 };

/// One window's lines (one per place and velocity) and each of its places' best line this
/// frame.
#[derive(Debug, Clone)]
pub(crate) struct Window {
    /// Its first place.
    pub(crate) start: usize,
    /// The frame from which its lines carry enough history to sample the null.
    pub(crate) warm_from: u64,
    /// The lines ending at each place, velocity after velocity (`WINDOW` slots each), and the
    /// next frame's.
    slots: Vec<Slot>,
    next: Vec<Slot>,
    /// The frame's distances of its places, and the best line of each.
    pub(crate) distance: Vec<f32>,
    z: Vec<f32>,
    pub(crate) score: Vec<f32>,
    pub(crate) velocity: Vec<f32>,
    pub(crate) length: Vec<u32>,
    pub(crate) recent: Vec<f32>,
}

impl Window {
    fn new(params: &Params, start: usize, warm_from: u64) -> Self {
        let slots = vec![EMPTY; params.velocities().len() * WINDOW];
        Self {
            start,
            warm_from,
            next: slots.clone(),
            slots,
            distance: Vec::new(),
            z: Vec::new(),
            score: Vec::new(),
            velocity: Vec::new(),
            length: Vec::new(),
            recent: Vec::new(),
        }
    }

    /// Places of the window in a map of `n` places.
    pub(crate) fn len(&self, n: usize) -> usize {
        n.saturating_sub(self.start).min(WINDOW)
    }

    /// Forgets every frame.
    pub(crate) fn clear(&mut self) {
        self.slots.fill(EMPTY);
    }

    /// Scores the window's places of a map of `n` places (`distance` asked once each).
    pub(crate) fn score<E>(
        &mut self,
        n: usize,
        mut distance: impl FnMut(usize) -> Result<f32, E>,
    ) -> Result<(), E> {
        self.distance.clear();
        for j in self.start..self.start + self.len(n) {
            self.distance.push(distance(j)?);
        }
        Ok(())
    }

    /// Advances the window's lines by its places' normalised distances (`z` of the distances
    /// [`Window::score`] gave) as the hypotheses advance (each line moves by its velocity to the place its position rounds
    /// to, the best of those reaching a place and velocity goes on, and a place and velocity
    /// no line reaches begins a fresh one), keeping each place's best line, its recent support
    /// bias-corrected by `correction`. The frame comes `elapsed` frames after the last: a line
    /// moves `velocity · elapsed` places.
    pub(crate) fn advance(
        &mut self,
        (velocities, elapsed): (&[f64], u32),
        z: impl Fn(f32) -> f32,
        decay: f32,
        short: f32,
        correction: &[f32],
        segments: &Segments,
    ) {
        let len = self.distance.len();
        self.z.clear();
        self.z.extend(self.distance.iter().map(|&d| z(d)));
        self.score.clear();
        self.score.resize(len, f32::INFINITY);
        self.velocity.clear();
        self.velocity.resize(len, 0.0);
        self.length.clear();
        self.length.resize(len, 0);
        self.recent.clear();
        self.recent.resize(len, 0.0);
        let (keep, fresh) = (1.0 - decay, 1.0 - short);
        self.next.fill(EMPTY);
        for (vi, &v) in velocities.iter().enumerate() {
            let vf = (v * f64::from(elapsed)) as f32;
            let old = &self.slots[vi * WINDOW..(vi + 1) * WINDOW];
            let new = &mut self.next[vi * WINDOW..(vi + 1) * WINDOW];
            for s in old.iter().filter(|s| s.length > 0) {
                let pos = s.pos + vf;
                // pos >= 0: rounded half up, as `f32::round` (a libm call on baseline x86-64)
                let o = (pos + 0.5) as usize;
                let from = self.start + (s.pos + 0.5) as usize;
                if let Some(t) = new.get_mut(o).filter(|_| o < len)
                    && segments.same(from, self.start + o)
                    && (t.length == 0 || s.score < t.score)
                {
                    *t = Slot { pos, ..*s };
                }
            }
            for (o, t) in new[..len].iter_mut().enumerate() {
                let zj = self.z[o];
                *t = if t.length == 0 {
                    Slot { pos: o as f32, score: keep * zj, recent: fresh * zj, length: 1 }
                } else {
                    let go_on = t.score < 0.0;
                    Slot {
                        pos: t.pos,
                        score: decay * t.score.min(0.0) + keep * zj,
                        recent: fresh * zj + if go_on { short * t.recent } else { 0.0 },
                        length: if go_on { t.length.min(MAX_LENGTH - 1) + 1 } else { 1 },
                    }
                };
                if t.score < self.score[o] {
                    self.score[o] = t.score;
                    self.velocity[o] = v as f32;
                    self.length[o] = t.length;
                    self.recent[o] = t.recent;
                }
            }
        }
        std::mem::swap(&mut self.slots, &mut self.next);
        for (r, &l) in self.recent.iter_mut().zip(&self.length) {
            if let Some(c) = correction.get(l as usize) {
                *r *= c;
            }
        }
    }
}

/// The windows of the null's sample, spread over the map: while the map has no more than
/// `WINDOWS · WINDOW` places they tile it from its start; beyond, window `i` lies at a random
/// place of the `i`-th of `WINDOWS` equal strata of the map (a stratified sample: every part
/// of the map, every session, is represented), and as the map grows one window at a time is
/// placed anew in its grown stratum, one per growth of the map by `2^(1/WINDOWS)`, so each
/// window moves once per doubling and the others keep their history meanwhile.
#[derive(Debug, Clone)]
pub(crate) struct Windows {
    pub(crate) all: Vec<Window>,
    /// The next window to place anew, and the map's size at the last placement.
    next: usize,
    placed_at: usize,
    rng: SplitMix,
    warm_frames: u64,
    /// Places at a window's start whose lines lack history from its left.
    pub(crate) warm_places: usize,
}

impl Windows {
    pub(crate) fn new(params: &Params) -> Self {
        let all = (0..WINDOWS).map(|i| Window::new(params, i * WINDOW, 0)).collect();
        // A line of the fastest velocity crosses this many places in two lengths of frames
        // (λ^{2L} = e^{-2} of its weight lies further back); at most half a window.
        let warm_places =
            ((2 * params.length) as f64 * params.max_velocity).ceil().min((WINDOW / 2) as f64);
        Self {
            all,
            next: 0,
            placed_at: WINDOWS * WINDOW,
            rng: SplitMix::new(0x5eed_0002),
            warm_frames: WARM_LENGTHS * params.length as u64,
            warm_places: warm_places as usize,
        }
    }

    /// The start of window `i` in its stratum of a map of `n` places.
    fn draw(&mut self, i: usize, n: usize) -> usize {
        if n <= WINDOWS * WINDOW {
            return i * WINDOW;
        }
        let stratum = n / WINDOWS;
        i * stratum + self.rng.below(stratum.saturating_sub(WINDOW) + 1)
    }

    /// Places every window anew over a map of `n` places, their lines cleared; they sample
    /// the null from frame `warm_from`.
    pub(crate) fn lay_out(&mut self, n: usize, warm_from: u64) {
        for i in 0..self.all.len() {
            let start = self.draw(i, n);
            let w = &mut self.all[i];
            w.start = start;
            w.warm_from = warm_from;
            w.clear();
        }
        self.next = 0;
        self.placed_at = n.max(WINDOWS * WINDOW);
    }

    /// Follows a map grown to `n` places at frame `frame`: places one window anew when the map
    /// has grown by `2^(1/WINDOWS)` since the last placement.
    pub(crate) fn grow(&mut self, n: usize, frame: u64) {
        let growth = 2f64.powf(1.0 / WINDOWS as f64);
        if (n as f64) < self.placed_at as f64 * growth {
            return;
        }
        let i = self.next;
        let start = self.draw(i, n);
        let warm_from = frame + self.warm_frames;
        let w = &mut self.all[i];
        w.start = start;
        w.warm_from = warm_from;
        w.clear();
        self.next = (i + 1) % self.all.len();
        self.placed_at = n;
    }

    /// Frames a window placed anew waits before it samples the null.
    pub(crate) fn warm_frames(&self) -> u64 {
        self.warm_frames
    }
}
