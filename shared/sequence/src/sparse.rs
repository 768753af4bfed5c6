//! The sequence matcher at scale: the same decisions as [`crate::SequenceMatcher`] from the
//! index's candidates of each frame, with a per-frame cost and a state bounded by constants,
//! not by the map.

use crate::aliases::{Aliases, ranges_outside};
use crate::calibrate::{
    Candidate, Decision, GAUSS_TAIL, MIN_TAIL, Status, TAIL, short_line, standardised, status,
};
use crate::hypotheses::{HYPOTHESES, Hypotheses};
use crate::matcher::SeqError;
use crate::params::Params;
use crate::pool::Pool;
use crate::segments::Segments;
use crate::stationary::Stationary;
use crate::windows::{WINDOW, WINDOWS, Windows};

/// Errors of [`SparseMatcher::push`]: a bad distance (given or returned by the re-scoring
/// callback) or a candidate outside the row. Each names the frame and the offending value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SparseError {
    /// A distance is NaN, infinite or negative, or the settings are refused.
    #[error(transparent)]
    Seq(#[from] SeqError),
    /// A candidate's place is not one of the frame's places.
    #[error("frame {frame}: candidate place {place} is not among the row's {places} places")]
    CandidateOutOfRange {
        /// The frame's number.
        frame: u64,
        /// The candidate's place.
        place: usize,
        /// The row's places.
        places: usize,
    },
}

/// Line lengths below this get the recent support's bias correction (as the dense matcher's).
const CORRECTED: usize = 40;

/// Candidates per frame the sparse matcher is built for (what the caller should ask the index
/// for): a true revisit's places are among a frame's nearest, and one frame among its
/// candidates is enough to start its line, which then goes on without the index.
pub const SPARSE_CANDIDATES: usize = 32;

/// Places from which `mapper.sequence_matcher = "auto"` runs the sparse matcher instead of the
/// dense one. The dense matcher's cost grows with the map (3.2-4.9 ms a frame at 10^5 places
/// on the 2-core reference machine, within its 5 ms budget there: docs/PERFORMANCE.md,
/// Sequence matcher) while the sparse one's stays near 0.9 ms; below it the dense matcher,
/// which sees every place, is the more accurate (docs/algorithms/sequence.md, "At a million
/// places").
pub const AUTO_SPARSE_FROM: usize = 100_000;

/// The online sequence matcher over the index's candidates: per frame, the places the index
/// returns for the frame with their exact distances, and a callback that gives the exact
/// distance of the frame to any place of the row (`0..places`); out, the same [`Decision`]
/// as [`crate::SequenceMatcher`]'s, with the same [`Params`].
///
/// What it keeps instead of a line per place and velocity (docs/algorithms/sequence.md, "At
/// a million places"):
///
/// - **line hypotheses**: straight lines that begin at a frame's candidates (one per velocity)
///   and advance by their velocity every frame, each scored with the exact distance of the
///   frame to the place its position rounds to, by the dense recursion along its own path; the
///   best 2048 with a history better than neutral are kept. The frame's best is the best of
///   them (and of the windows below).
/// - **the map's sample**: 4 windows of 512 consecutive places, stratified over the map, that
///   carry a line for every place and velocity moving as the hypotheses move (every place of a
///   window scored every frame): the scores every place would have if every place were a
///   candidate. Their distances give the row's mean and deviation (and the stationary test's
///   row); their places outside the best's neighbourhood and its linked places' are a sample
///   of the null: its mean and deviation, its recent support's, and its lower tail (the best
///   10 %, fitted as the dense decision fits it) come from them, and `E` counts the row's null
///   places.
///
/// Per frame, besides the caller's index query: at most [`SparseMatcher::max_rescorings`]
/// (4 096) calls of the distance callback, `WINDOWS · WINDOW · velocities` line updates
/// (2 048 places × 17), and a sort of at most `2048 + candidates · velocities` hypotheses: no
/// term grows with the map. State: [`SparseMatcher::state_bytes`] (1.2 MB by default, whatever
/// the map's size), plus the links as the dense matcher's.
///
/// Where it differs from the dense matcher: a line's fractional position is rounded to a place
/// (the dense matcher interpolates the state between places, which smooths its fractional
/// lines), and the best and the null are lines of that kind alike; a chance line that no
/// candidate began and no window holds cannot be the best; the null is a sample.
#[derive(Debug, Clone)]
pub struct SparseMatcher {
    params: Params,
    velocities: Vec<f64>,
    frames: u64,
    /// No frame since the last reset: the windows are laid out afresh at the next.
    fresh: bool,
    places: usize,
    hypotheses: Hypotheses,
    windows: Windows,
    /// The windows' distances of the frame, one after the other: the stationary test's row.
    row: Vec<f32>,
    distances: Pool,
    null: Pool,
    support: Pool,
    correction: Vec<f32>,
    stationary: Stationary,
    last: Option<Decision>,
    aliases: Aliases,
    rescored: usize,
    excluded: Vec<(usize, usize)>,
    roots: Vec<u32>,
    tail: Vec<f64>,
    segments: Segments,
}

/// The distance callback, checked and counted.
struct Scorer<F> {
    f: F,
    frame: u64,
    calls: usize,
}

impl<F: FnMut(usize) -> f32> Scorer<F> {
    fn get(&mut self, place: usize) -> Result<f32, SeqError> {
        self.calls += 1;
        let d = (self.f)(place);
        if d.is_finite() && d >= 0.0 {
            Ok(d)
        } else {
            Err(SeqError::BadDistance { frame: self.frame, place, value: d })
        }
    }
}

/// The frame's best line: where, its score and what the decision reports of it.
#[derive(Debug, Clone, Copy)]
struct BestLine {
    place: usize,
    score: f32,
    velocity: f32,
    length: u32,
    recent: f32,
    distance: f32,
}

impl SparseMatcher {
    /// A matcher that has seen no frame; refuses invalid settings naming the key.
    pub fn new(params: Params) -> Result<Self, SeqError> {
        params.validate()?;
        let short = params.support_decay() as f32;
        let correction =
            (0..CORRECTED).map(|len| 1.0 / (1.0 - short.powi(len as i32).min(0.999_999))).collect();
        Ok(Self {
            params,
            velocities: params.velocities(),
            frames: 0,
            fresh: true,
            places: 0,
            hypotheses: Hypotheses::default(),
            windows: Windows::new(&params),
            row: Vec::new(),
            distances: Pool::default(),
            null: Pool::default(),
            support: Pool::default(),
            correction,
            stationary: Stationary::default(),
            last: None,
            aliases: Aliases::default(),
            rescored: 0,
            excluded: Vec::new(),
            roots: Vec::new(),
            tail: Vec::new(),
            segments: Segments::default(),
        })
    }

    /// The settings.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Frames seen so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Places of the last row.
    pub fn places(&self) -> usize {
        self.places
    }

    /// Line hypotheses held.
    pub fn hypotheses(&self) -> usize {
        self.hypotheses.all.len()
    }

    /// Calls of the distance callback in the last [`SparseMatcher::push`]: the frame's
    /// re-scorings, at most [`SparseMatcher::max_rescorings`].
    pub fn rescored(&self) -> usize {
        self.rescored
    }

    /// The most calls of the distance callback one frame makes, whatever the map's size: the
    /// windows' places (4 × 512) and one per place the held hypotheses reach (at most 2 048;
    /// the candidates' distances are given).
    pub fn max_rescorings() -> usize {
        WINDOWS * WINDOW + HYPOTHESES
    }

    /// Bytes of state held between frames with these settings, whatever the map's size: the
    /// windows' lines (16 bytes per place and velocity, twice, and 32 per place: its
    /// distance, z-score, best line and the stationary test's two rows, for 2 048 places) and
    /// the hypotheses (32 bytes each, at most 2 048 kept; a frame adds up to
    /// `candidates × velocities` before it prunes). The places' links add at most 8 bytes per
    /// place up to the highest linked one, as the dense matcher's.
    pub fn state_bytes(params: &Params) -> usize {
        let v = params.velocities().len();
        WINDOWS * WINDOW * (32 * v + 32) + HYPOTHESES * 32
    }

    /// Tells the matcher that places `a` and `b` are one physical place (an accepted closure
    /// between two of the map's places), as [`crate::SequenceMatcher::link`].
    pub fn link(&mut self, a: usize, b: usize) {
        self.aliases.link(a, b);
    }

    /// The places fall apart into segments beginning at `starts` (the map's sessions), as
    /// [`crate::SequenceMatcher::set_segments`]: no line hypothesis, and no line of the
    /// windows, runs from one segment into the next.
    pub fn set_segments(&mut self, starts: &[usize]) {
        self.segments = Segments::new(starts);
    }

    /// The segments' starts, ascending.
    pub fn segments(&self) -> &[usize] {
        self.segments.starts()
    }

    /// Forgets every frame (a new traversal against the same places); the places' links stay.
    pub fn reset(&mut self) {
        self.frames = 0;
        self.fresh = true;
        self.hypotheses.clear();
        for w in &mut self.windows.all {
            w.clear();
        }
        self.distances = Pool::default();
        self.null = Pool::default();
        self.support = Pool::default();
        self.stationary = Stationary::default();
        self.last = None;
    }

    /// The decision [`SparseMatcher::push`] would return, without taking the frame in (the
    /// state stays as it is). Costs a copy of the state (bounded, [`SparseMatcher::state_bytes`])
    /// and a push.
    pub fn peek<F: FnMut(usize) -> f32>(
        &self,
        places: usize,
        candidates: &[(usize, f32)],
        distance: F,
    ) -> Result<Decision, SparseError> {
        self.clone().push(places, candidates, distance)
    }

    /// [`SparseMatcher::peek`] of a frame that comes `elapsed` frames after the last one
    /// ([`SparseMatcher::push_elapsed`]).
    pub fn peek_elapsed<F: FnMut(usize) -> f32>(
        &self,
        (places, elapsed): (usize, u32),
        candidates: &[(usize, f32)],
        distance: F,
    ) -> Result<Decision, SparseError> {
        self.clone().push_elapsed((places, elapsed), candidates, distance)
    }

    /// Takes the next query frame: its row's `places` (the places `0..places` it may match),
    /// the index's `candidates` among them as `(place, exact distance)` (any order; the
    /// nearest [`SPARSE_CANDIDATES`] are what the matcher is built for), and `distance`, the
    /// exact distance of the frame to any place of the row, which the matcher asks for the
    /// places its lines reach and those of its samples. Returns the frame's decision. A row
    /// shorter than the previous one (places removed) forgets the lines and links of the
    /// places beyond it.
    pub fn push<F: FnMut(usize) -> f32>(
        &mut self,
        places: usize,
        candidates: &[(usize, f32)],
        distance: F,
    ) -> Result<Decision, SparseError> {
        self.push_elapsed((places, 1), candidates, distance)
    }

    /// [`SparseMatcher::push`] of a frame that comes `elapsed` frames after the last one
    /// pushed (as `SequenceMatcher::push_elapsed`: every line moves `velocity · elapsed`
    /// places; a stationary frame moves none). `elapsed` 0 is refused.
    pub fn push_elapsed<F: FnMut(usize) -> f32>(
        &mut self,
        (places, elapsed): (usize, u32),
        candidates: &[(usize, f32)],
        distance: F,
    ) -> Result<Decision, SparseError> {
        let frame = self.frames;
        if elapsed == 0 {
            return Err(SeqError::NoTimeElapsed { frame }.into());
        }
        for &(place, d) in candidates {
            if place >= places {
                return Err(SparseError::CandidateOutOfRange { frame, place, places });
            }
            if !(d.is_finite() && d >= 0.0) {
                return Err(SeqError::BadDistance { frame, place, value: d }.into());
            }
        }
        let mut scorer = Scorer { f: distance, frame, calls: 0 };
        let result = self.frame((places, elapsed), candidates, &mut scorer);
        self.rescored = scorer.calls;
        Ok(result?)
    }

    fn frame<F: FnMut(usize) -> f32>(
        &mut self,
        (n, elapsed): (usize, u32),
        candidates: &[(usize, f32)],
        scorer: &mut Scorer<F>,
    ) -> Result<Decision, SeqError> {
        let frame = self.frames;
        if n < self.places {
            self.hypotheses.all.retain(|h| h.place < n);
            self.aliases.truncate(n);
            if !self.fresh {
                let warm = frame + self.windows.warm_frames();
                self.windows.lay_out(n, warm);
            }
        }
        if self.fresh {
            self.windows.lay_out(n, 0);
        } else {
            self.windows.grow(n, frame);
        }
        self.places = n;
        self.row.clear();
        for w in &mut self.windows.all {
            w.score(n, |j| scorer.get(j))?;
            self.row.extend_from_slice(&w.distance);
        }
        let ratio = self.params.stationary_ratio;
        if ratio > 0.0
            && self.stationary.is_stationary(ratio, &self.row)
            && let Some(last) = self.last.filter(|l| l.best.is_none_or(|c| c.index < n))
        {
            self.frames += 1;
            return Ok(Decision { frame, stationary: true, ..last });
        }
        // The row's mean and deviation from the windows' places, shrunk towards the recent
        // rows' as the dense matcher's normalisation.
        let (sum, sq) = self.row.iter().fold((0f64, 0f64), |(s, q), &d| {
            let d = f64::from(d);
            (s + d, q + d * d)
        });
        let len = self.row.len();
        let e = self.distances.estimate(len, sum, sq, self.params.min_null as f64);
        self.distances.add(len, sum, sq, self.params.decay());
        let (mean, sd) = (e.mean, e.var.sqrt());
        let z = move |d: f32| if sd > 0.0 { ((f64::from(d) - mean) / sd) as f32 } else { 0.0 };
        let decay = self.params.decay() as f32;
        let short = self.params.support_decay() as f32;
        for w in &mut self.windows.all {
            w.advance(
                (&self.velocities, elapsed),
                z,
                decay,
                short,
                &self.correction,
                &self.segments,
            );
        }
        self.hypotheses.advance((&self.velocities, elapsed), n, &self.segments);
        self.hypotheses.score(candidates, |j| scorer.get(j))?;
        self.hypotheses.update(self.velocities.len(), z, decay, short);
        let decision = self.decide(frame, n);
        self.hypotheses.prune();
        self.frames += 1;
        self.fresh = false;
        self.last = Some(decision);
        Ok(decision)
    }

    /// The frame's best line: the best hypothesis or window place (the lowest score, then the
    /// lowest place, then the slowest line, as the dense matcher's first of equals).
    fn best(&self, n: usize) -> Option<BestLine> {
        let mut best: Option<BestLine> = None;
        let mut offer = |b: BestLine| {
            if best.is_none_or(|o| b.score < o.score || (b.score == o.score && b.place < o.place)) {
                best = Some(b);
            }
        };
        for h in &self.hypotheses.all {
            let Some(distance) = self.hypotheses.distance_at(h.place) else { continue };
            let c = self.correction.get(h.length as usize).copied().unwrap_or(1.0);
            offer(BestLine {
                place: h.place,
                score: h.score,
                velocity: self.velocities[usize::from(h.line)] as f32,
                length: h.length,
                recent: h.recent * c,
                distance,
            });
        }
        for w in &self.windows.all {
            for o in 0..w.len(n) {
                offer(BestLine {
                    place: w.start + o,
                    score: w.score[o],
                    velocity: w.velocity[o],
                    length: w.length[o],
                    recent: w.recent[o],
                    distance: w.distance[o],
                });
            }
        }
        best
    }

    /// Decides the frame as the dense matcher's decision does (`calibrate::decide`), with the
    /// null's statistics and tail from the windows' places outside the excluded ranges and `E`
    /// counting every null place of the row.
    fn decide(&mut self, frame: u64, n: usize) -> Decision {
        let Some(best) = self.best(n) else {
            return Decision {
                frame,
                status: Status::TooFewCandidates,
                best: None,
                stationary: false,
            };
        };
        let p = &self.params;
        let lo = best.place.saturating_sub(p.neighbourhood);
        let hi = best.place.saturating_add(p.neighbourhood).min(n - 1);
        self.aliases.excluded((lo, hi), p.neighbourhood, n, &mut self.excluded, &mut self.roots);
        let null_places = n - self.excluded.iter().map(|&(a, b)| b - a + 1).sum::<usize>();
        // The sample: the windows' places outside the excluded ranges, past their first
        // places (lines from the left lack history there; none lack it at the map's start).
        // Windows placed anew join once warm; the cold ones only when none is warm.
        let any_warm = self.windows.all.iter().any(|w| frame >= w.warm_from);
        let skip = self.windows.warm_places;
        let (mut ns, mut sum, mut sq, mut rsum, mut rsq) = (0usize, 0f64, 0f64, 0f64, 0f64);
        self.tail.clear();
        for w in &self.windows.all {
            if any_warm && frame < w.warm_from {
                continue;
            }
            let len = w.len(n);
            let from = if w.start == 0 { 0 } else { skip.min(len) };
            for (s, e) in ranges_outside(&self.excluded, n) {
                let (s, e) = (s.max(w.start + from), e.min(w.start + len));
                for j in s..e {
                    let (c, r) =
                        (f64::from(w.score[j - w.start]), f64::from(w.recent[j - w.start]));
                    sum += c;
                    sq += c * c;
                    rsum += r;
                    rsq += r * r;
                    self.tail.push(c);
                }
                ns += e.saturating_sub(s);
            }
        }
        let prior = p.min_null as f64;
        let c_best = f64::from(best.score);
        let e = self.null.estimate(ns, sum, sq, prior);
        self.null.add(ns, sum, sq, p.decay());
        let z = standardised(e.mean, e.var, c_best);
        let log_e = log_expected_false(&mut self.tail, null_places, e.mean, e.var.sqrt(), z);
        let log_e = short_line(p, best.length, log_e);
        let confidence = (-log_e.exp()).exp();
        let es = self.support.estimate(ns, rsum, rsq, prior);
        self.support.add(ns, rsum, rsq, p.decay());
        let support_z = standardised(es.mean, es.var, f64::from(best.recent));
        // The values behind the decision: the row's null places (not the sample's) and the
        // prior's weight.
        let support = e.support - ns as f64 + null_places as f64;
        let status = status(p, support, confidence, support_z);
        let candidate = Candidate {
            index: best.place,
            distance: best.distance,
            score: best.score,
            z,
            log_expected_false: log_e,
            confidence,
            support_z,
            velocity: best.velocity,
            length: best.length,
        };
        Decision { frame, status, best: Some(candidate), stationary: false }
    }
}

/// `ln E` for a best `z` null deviations below the null's mean: the dense decision's
/// peaks-over-threshold fit (`calibrate`) of the sample's best 10 % (`scores`, raw; `mean`
/// and `sd` the null's), scaled to the row's `null_places`: `E = 0.1 · null_places ·
/// exp(−(z − u)/β)`. A sample of fewer than 50 places gets the normal tail's u and β.
fn log_expected_false(scores: &mut [f64], null_places: usize, mean: f64, sd: f64, z: f64) -> f64 {
    if !z.is_finite() {
        return -1e300;
    }
    let k = (scores.len() as f64 * TAIL).floor() as usize;
    let (u, beta) = if k >= MIN_TAIL && sd > 0.0 {
        for c in scores.iter_mut() {
            *c = (mean - *c) / sd;
        }
        let cut = scores.len() - k;
        scores.select_nth_unstable_by(cut, |a, b| a.total_cmp(b));
        let top = &scores[cut..];
        let u = top.iter().copied().fold(f64::INFINITY, f64::min);
        let beta = top.iter().map(|t| t - u).sum::<f64>() / k as f64;
        (u, beta.max(1e-6))
    } else {
        GAUSS_TAIL
    };
    (null_places.max(1) as f64 * TAIL).ln() - (z - u) / beta
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::log_normal_tail;

    #[test]
    fn the_tail_of_a_normal_sample_gives_the_normal_tail() {
        // A large sample of standard normal deviations (by inverting Q on a grid): E of a best
        // at z = 4 should be near n · Q(4) within the exponential fit's excess.
        let q = |x: f64| log_normal_tail(x).exp();
        let mut s: Vec<f64> = (1..20_000)
            .map(|i| {
                let p = i as f64 / 20_000.0;
                let (mut lo, mut hi) = (-10.0, 10.0);
                for _ in 0..60 {
                    let mid = 0.5 * (lo + hi);
                    if q(mid) > p { lo = mid } else { hi = mid }
                }
                -0.5 * (lo + hi)
            })
            .collect();
        let le = log_expected_false(&mut s, 1_000_000, 0.0, 1.0, 4.0);
        let want = (1e6 * q(4.0)).ln();
        // the exponential tail is heavier than the normal one: E above, within a factor 20
        assert!(le > want && le < want + 20f64.ln(), "{le} vs {want}");
    }
}
