//! The sparse matcher's line hypotheses: straight lines through the map that begin at the
//! index's candidates of a frame and advance by their velocity every frame, each scored with
//! the exact distance of the frame to the place it reaches. Each line follows the dense
//! matcher's recursion along its own path (`S ← λ · min(0, S) + (1 − λ) · z`, the recent
//! support likewise), so a line's score is the dense matcher's score of the same line; only
//! the lines worth keeping are kept (the best [`HYPOTHESES`] with a history better than
//! neutral), which is what bounds the work by the candidates and not by the map.

use crate::segments::Segments;

/// Lines kept from one frame to the next: the best this many by score. With the index's 32
/// candidates of a frame and 17 velocities a frame spawns at most 544 lines, so a fresh line
/// has about four frames' worth of room before it must beat the lines already held: a true
/// revisit's line does so within a frame or two (its places are among the nearest), a chance
/// line's score drifts back towards 0 and is dropped.
pub(crate) const HYPOTHESES: usize = 2048;

/// Longest line length kept (frames), as the dense matcher's u16 state.
const MAX_LENGTH: u32 = u16::MAX as u32;

/// One line: where it is, its velocity, and its running score, recent support and length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Hypothesis {
    /// Position along the map's places (fractional for a fractional velocity).
    pub(crate) pos: f64,
    /// The place it reaches this frame: `pos` rounded.
    pub(crate) place: usize,
    /// Index of its velocity in `Params::velocities`.
    pub(crate) line: u8,
    pub(crate) score: f32,
    pub(crate) recent: f32,
    pub(crate) length: u32,
}

/// The lines held, and the frame's scored places (ascending) with their distances.
#[derive(Debug, Clone, Default)]
pub(crate) struct Hypotheses {
    pub(crate) all: Vec<Hypothesis>,
    places: Vec<usize>,
    distance: Vec<f32>,
    candidates: Vec<(usize, f32)>,
}

impl Hypotheses {
    /// Forgets every line.
    pub(crate) fn clear(&mut self) {
        self.all.clear();
    }

    /// Moves every line one frame on by its velocity times the frames `elapsed`, drops those
    /// that leave the `n` places or their segment (`segments`: the map's sessions), and keeps
    /// one line per place and velocity (the best: the dense matcher has one). Leaves the lines
    /// sorted by (place, velocity).
    pub(crate) fn advance(
        &mut self,
        (velocities, elapsed): (&[f64], u32),
        n: usize,
        segments: &Segments,
    ) {
        let e = f64::from(elapsed);
        self.all.retain_mut(|h| {
            let from = h.place;
            h.pos += velocities[usize::from(h.line)] * e;
            // pos >= 0: rounded half up, as `f64::round` (a libm call on baseline x86-64)
            h.place = (h.pos + 0.5) as usize;
            h.place < n && segments.same(from, h.place)
        });
        self.all.sort_unstable_by(|a, b| {
            (a.place, a.line).cmp(&(b.place, b.line)).then(a.score.total_cmp(&b.score))
        });
        self.all.dedup_by(|later, first| later.place == first.place && later.line == first.line);
    }

    /// Scores the frame's places: those the lines reach and the candidates (whose distances
    /// are given). `distance` is asked for every other place, once.
    pub(crate) fn score<E>(
        &mut self,
        candidates: &[(usize, f32)],
        mut distance: impl FnMut(usize) -> Result<f32, E>,
    ) -> Result<(), E> {
        self.candidates.clear();
        self.candidates.extend_from_slice(candidates);
        self.candidates.sort_unstable_by_key(|c| c.0);
        self.candidates.dedup_by_key(|c| c.0);
        self.places.clear();
        self.distance.clear();
        let mut ci = 0;
        let mut last = None;
        for h in &self.all {
            let p = h.place;
            if last == Some(p) {
                continue;
            }
            last = Some(p);
            while let Some(&(c, d)) = self.candidates.get(ci).filter(|c| c.0 < p) {
                self.places.push(c);
                self.distance.push(d);
                ci += 1;
            }
            if let Some(&(_, d)) = self.candidates.get(ci).filter(|c| c.0 == p) {
                self.places.push(p);
                self.distance.push(d);
                ci += 1;
            } else {
                self.places.push(p);
                self.distance.push(distance(p)?);
            }
        }
        for &(c, d) in &self.candidates[ci..] {
            self.places.push(c);
            self.distance.push(d);
        }
        Ok(())
    }

    /// The distance of a place scored this frame.
    pub(crate) fn distance_at(&self, place: usize) -> Option<f32> {
        self.places.binary_search(&place).ok().map(|i| self.distance[i])
    }

    /// Advances every line's score by this frame's normalised distance of its place (`z` of
    /// the raw distance), then adds a fresh line at every candidate for each velocity that has
    /// none there (a line that goes on scores at least as well as a fresh one at the same place
    /// and velocity: `λ · min(0, S) ≤ 0`).
    pub(crate) fn update(&mut self, lines: usize, z: impl Fn(f32) -> f32, decay: f32, short: f32) {
        let (keep, fresh) = (1.0 - decay, 1.0 - short);
        // `all` and `places` are both ascending by place: one merge.
        let mut i = 0;
        for h in &mut self.all {
            while self.places[i] < h.place {
                i += 1;
            }
            let zj = z(self.distance[i]);
            let go_on = h.score < 0.0;
            let s = decay * h.score.min(0.0) + keep * zj;
            let r = fresh * zj + if go_on { short * h.recent } else { 0.0 };
            h.length = if go_on { h.length.min(MAX_LENGTH - 1) + 1 } else { 1 };
            h.score = s;
            h.recent = r;
        }
        let held = self.all.len();
        for &(c, d) in &self.candidates {
            let zj = z(d);
            for line in 0..lines.min(usize::from(u8::MAX)) {
                let line = line as u8;
                let key = (c, line);
                if self.all[..held].binary_search_by(|h| (h.place, h.line).cmp(&key)).is_err() {
                    self.all.push(Hypothesis {
                        pos: c as f64,
                        place: c,
                        line,
                        score: keep * zj,
                        recent: fresh * zj,
                        length: 1,
                    });
                }
            }
        }
    }

    /// Keeps the best [`HYPOTHESES`] lines whose history is better than neutral (score < 0):
    /// a line at 0 or above begins again next frame, as a fresh line at its next place would.
    pub(crate) fn prune(&mut self) {
        self.all.retain(|h| h.score < 0.0);
        if self.all.len() > HYPOTHESES {
            self.all.select_nth_unstable_by(HYPOTHESES, |a, b| a.score.total_cmp(&b.score));
            self.all.truncate(HYPOTHESES);
        }
    }
}
