//! The online sequence matcher: one distance row per query frame in, one decision out, in
//! O(places × velocities) time and memory per frame.

use crate::aliases::Aliases;
use crate::calibrate::{Decision, NullState, PathRow, decide};
use crate::lines::{Best, Line};
use crate::params::{ParamError, Params};
use crate::pool::Pool;
use crate::segments::Segments;
use crate::stationary::{Stationary, Verdict};

/// Errors of [`SequenceMatcher::push`]. Each names the frame and the offending value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SeqError {
    /// A distance is NaN, infinite or negative.
    #[error("frame {frame}: distance to place {place} is {value} (must be finite and >= 0)")]
    BadDistance {
        /// The frame's number.
        frame: u64,
        /// Position in the row.
        place: usize,
        /// The value.
        value: f32,
    },
    /// Zero frames elapsed since the last frame ([`SequenceMatcher::push_elapsed`]).
    #[error("frame {frame}: 0 frames elapsed since the last frame (must be >= 1)")]
    NoTimeElapsed {
        /// The frame's number.
        frame: u64,
    },
    /// Settings refused.
    #[error("sequence matcher: {0}")]
    Params(#[from] ParamError),
}

/// Line lengths below this get the recent support's bias correction (beyond it, it is < 1e-5).
const CORRECTED: usize = 40;

/// The running state of the sequence matcher over a growing (or fixed) list of places.
///
/// Each call to [`SequenceMatcher::push`] takes the current query frame's Euclidean distances
/// to the places `0..n` (a two-run reference traversal, or for a single run the map's places
/// older than the exclusion window: `n` may grow between frames) and returns the frame's
/// [`Decision`]. For every velocity `v` of [`Params::velocities`] and place `j`:
///
/// ```text
/// z[j]        = (d[j] - mean) / sd                           the row, normalised
/// S_v,t[j]    = λ · min(0, S_v,t-1[j - v]) + (1 - λ) · z[j],   λ = 1 - 1/L
/// ```
///
/// the exponentially weighted mean normalised distance along the straight line of slope `v`
/// that ends at place `j` (SeqSLAM's trajectory, summed incrementally; `S[j - v]` is linearly
/// interpolated for a fractional `v`; the `min(0, ·)` lets a line begin at any frame with a
/// neutral history: the start of a loop). A place's score is its best line's.
#[derive(Debug, Clone)]
pub struct SequenceMatcher {
    params: Params,
    frames: u64,
    lines: Vec<Line>,
    z: Vec<f32>,
    /// The best line of each place after the last frame taken in.
    best: BestRows,
    /// The same for a frame only looked at ([`SequenceMatcher::peek`]); empty until then.
    peeked: BestRows,
    /// Distance statistics of recent rows (the normalisation of small rows).
    distances: Pool,
    /// The null's statistics of recent rows (the decision of small rows).
    null: NullState,
    /// `1 / (1 - short^len)` by line length: the recent support's bias correction.
    correction: Vec<f32>,
    /// The stationary-frame test and the last moving frame's decision.
    stationary: Stationary,
    last: Option<Decision>,
    /// The places known to be one (accepted closures between places): kept across `reset`.
    aliases: Aliases,
    /// Where the rows' places fall apart into segments (the map's sessions): no line crosses
    /// from one into the next. Kept across `reset`.
    segments: Segments,
}

impl SequenceMatcher {
    /// A matcher that has seen no frame; refuses invalid settings naming the key.
    pub fn new(params: Params) -> Result<Self, SeqError> {
        params.validate()?;
        let lines = params.velocities().into_iter().map(Line::new).collect();
        let short = params.support_decay() as f32;
        let correction =
            (0..CORRECTED).map(|len| 1.0 / (1.0 - short.powi(len as i32).min(0.999_999))).collect();
        Ok(Self {
            params,
            frames: 0,
            lines,
            z: Vec::new(),
            best: BestRows::default(),
            peeked: BestRows::default(),
            distances: Pool::default(),
            null: NullState::default(),
            correction,
            stationary: Stationary::default(),
            last: None,
            aliases: Aliases::default(),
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

    /// Places in the state (the length of the last row).
    pub fn places(&self) -> usize {
        self.best.score.len()
    }

    /// Bytes of state held for `places` places with these settings (what the matcher's memory
    /// is bounded by): 20 bytes per place and velocity (double-buffered lines: score, recent
    /// support, length in u16), 24 per place (its z-score, the best line's four values and the
    /// last moving row the stationary test compares with), and for the places' links
    /// ([`SequenceMatcher::link`]) at most 8 more per place (group pointer and member entry,
    /// plus the hash map's overhead per group). A matcher that has been asked to
    /// [`SequenceMatcher::peek`] holds 16 bytes per place more (the looked-at frame's best
    /// lines).
    pub fn state_bytes(params: &Params, places: usize) -> usize {
        places * (20 * params.velocities().len() + 24)
    }

    /// Tells the matcher that places `a` and `b` of its rows are one physical place: an
    /// accepted closure between two of the map's places (a single run: the closing frame, once
    /// stored as place `a`, and its match `b`). Linked places are one group for good (until
    /// the rows shrink below them); a decision's null then leaves out the neighbourhoods of
    /// every place linked to one in the best's neighbourhood, so that on a route driven many
    /// times the earlier laps at the same spot do not count as chance places that score as
    /// well as the best. A two-run matcher (a fixed reference) has nothing to link.
    pub fn link(&mut self, a: usize, b: usize) {
        self.aliases.link(a, b);
    }

    /// Tells the matcher that the rows' places fall apart into segments beginning at `starts`
    /// (the first place of each of the map's sessions after the first; any order, 0 ignored):
    /// consecutive places of one segment are consecutive frames of one traversal, and the
    /// last place of a segment need not be near the next one's first in the world, so from the
    /// next frame on no line runs from one segment into the next (a line reaching a segment's
    /// first places begins there, neutral). Kept across [`SequenceMatcher::reset`] (it is about
    /// the places); the map's places being appended in order, a new session adds its start.
    pub fn set_segments(&mut self, starts: &[usize]) {
        self.segments = Segments::new(starts);
    }

    /// The segments' starts ([`SequenceMatcher::set_segments`]), ascending.
    pub fn segments(&self) -> &[usize] {
        self.segments.starts()
    }

    /// The sequence scores after the last frame, one per place (lower is better).
    pub fn scores(&self) -> &[f32] {
        &self.best.score
    }

    /// Forgets every frame (a new traversal against the same places); the places' links stay.
    pub fn reset(&mut self) {
        self.frames = 0;
        for l in &mut self.lines {
            l.clear();
        }
        self.distances = Pool::default();
        self.null = NullState::default();
        self.stationary = Stationary::default();
        self.last = None;
    }

    /// The decision [`SequenceMatcher::push`] would return for `distances`, without taking the
    /// frame in: the matcher's state stays as it is (only scratch buffers are written, so the
    /// next frames' decisions and [`SequenceMatcher::scores`] are those of a matcher that was
    /// never asked). A query frame that is not stored as a place (not a keyframe,
    /// `crate::keyframes`) is decided this way, so the matcher's state is a function of the
    /// stored frames alone. Costs what a push costs and allocates nothing once warm; only a
    /// row shorter than the last (places removed) is decided on a copy of the state.
    pub fn peek(&mut self, distances: &[f32]) -> Result<Decision, SeqError> {
        self.peek_elapsed(distances, 1)
    }

    /// [`SequenceMatcher::peek`] of a frame that comes `elapsed` frames after the last one
    /// ([`SequenceMatcher::push_elapsed`]).
    pub fn peek_elapsed(&mut self, distances: &[f32], elapsed: u32) -> Result<Decision, SeqError> {
        if distances.len() < self.best.score.len() {
            return self.clone().push_elapsed(distances, elapsed);
        }
        self.step(distances, false, elapsed)
    }

    /// Takes the next query frame's distance row and returns its decision. A row shorter than
    /// the previous one (places removed) forgets the lines and links of the places beyond it.
    pub fn push(&mut self, distances: &[f32]) -> Result<Decision, SeqError> {
        self.push_elapsed(distances, 1)
    }

    /// [`SequenceMatcher::push`] of a frame that comes `elapsed` frames after the last one
    /// pushed (1: the next frame; 2: one frame between them was dropped, as the frames'
    /// capture times say): every line moves `velocity · elapsed` places, so a line of the
    /// traversal's own speed stays on it across the gap. A stationary frame moves no line
    /// whatever its `elapsed`. `elapsed` 0 is refused.
    pub fn push_elapsed(&mut self, distances: &[f32], elapsed: u32) -> Result<Decision, SeqError> {
        self.step(distances, true, elapsed)
    }

    /// A frame's decision; `commit`: the frame is taken in (its lines, statistics and decision
    /// become the state), else only looked at.
    fn step(
        &mut self,
        distances: &[f32],
        commit: bool,
        elapsed: u32,
    ) -> Result<Decision, SeqError> {
        let frame = self.frames;
        if let Some(place) = distances.iter().position(|d| !(d.is_finite() && *d >= 0.0)) {
            return Err(SeqError::BadDistance { frame, place, value: distances[place] });
        }
        if elapsed == 0 {
            return Err(SeqError::NoTimeElapsed { frame });
        }
        if commit && distances.len() < self.best.score.len() {
            self.aliases.truncate(distances.len());
        }
        let ratio = self.params.stationary_ratio;
        let verdict = if ratio > 0.0 {
            self.stationary.judge(ratio, distances)
        } else {
            Verdict::Moving(None)
        };
        if verdict == Verdict::Stationary
            && let Some(last) =
                self.last.filter(|l| l.best.is_none_or(|c| c.index < distances.len()))
        {
            if commit {
                self.frames += 1;
            }
            return Ok(Decision { frame, stationary: true, ..last });
        }
        let sums = normalise(&self.params, &self.distances, distances, &mut self.z);
        let decay = self.params.decay() as f32;
        let short = self.params.support_decay() as f32;
        let rows = if commit { &mut self.best } else { &mut self.peeked };
        rows.reset(distances.len());
        let mut best = rows.best();
        // The line updates are plain loops: compiled for the widest vectors this CPU has.
        let (lines, z, seams) = (&mut self.lines, &self.z, self.segments.starts());
        dejavu_simd::simd(
            #[inline(always)]
            || {
                for line in lines.iter_mut() {
                    line.advance(z, u64::from(elapsed), decay, short, seams, &mut best);
                }
            },
        );
        // Bias-corrected: the mean of the frames the best line has, while it is young.
        for (r, &l) in rows.recent.iter_mut().zip(&rows.length) {
            if let Some(c) = self.correction.get(l as usize) {
                *r *= c;
            }
        }
        let pools = (self.null.null, self.null.support);
        let decision =
            decide(&self.params, frame, &rows.path(), distances, &self.aliases, &mut self.null);
        if commit {
            if let Verdict::Moving(change) = verdict {
                self.stationary.record(change, distances);
            }
            sums.add_to(&mut self.distances, self.params.decay());
            for line in &mut self.lines {
                line.commit();
            }
            self.frames += 1;
            self.last = Some(decision);
        } else {
            (self.null.null, self.null.support) = pools;
        }
        Ok(decision)
    }
}

/// Each place's best line of a frame: score, velocity, length, bias-corrected recent support.
#[derive(Debug, Clone, Default)]
struct BestRows {
    score: Vec<f32>,
    velocity: Vec<f32>,
    length: Vec<u32>,
    recent: Vec<f32>,
}

impl BestRows {
    /// No line yet at any of `n` places.
    fn reset(&mut self, n: usize) {
        self.score.clear();
        self.score.resize(n, f32::INFINITY);
        self.velocity.clear();
        self.velocity.resize(n, 0.0);
        self.length.clear();
        self.length.resize(n, 0);
        self.recent.clear();
        self.recent.resize(n, 0.0);
    }

    /// The rows the line updates offer their lines to.
    fn best(&mut self) -> Best<'_> {
        Best {
            score: &mut self.score,
            velocity: &mut self.velocity,
            length: &mut self.length,
            recent: &mut self.recent,
        }
    }

    /// The rows as the decision reads them.
    fn path(&self) -> PathRow<'_> {
        PathRow {
            score: &self.score,
            velocity: &self.velocity,
            length: &self.length,
            recent: &self.recent,
        }
    }
}

/// A row's count, sum and sum of squares: what it adds to the pool of recent rows.
pub(crate) struct RowSums {
    n: usize,
    sum: f64,
    sq: f64,
}

impl RowSums {
    /// Adds the row to `pool` after forgetting the old rows by `keep`.
    pub(crate) fn add_to(&self, pool: &mut Pool, keep: f64) {
        pool.add(self.n, self.sum, self.sq, keep);
    }
}

/// z-scores of a row against its mean and standard deviation, shrunk towards the recent rows'
/// (`pool`) by `min_null` values' weight: a large row is normalised by its own statistics, a
/// row of a few places mostly by the recent ones. All 0 where the spread is 0. Returns what
/// the row adds to the pool ([`RowSums::add_to`]) once the frame is taken in.
pub(crate) fn normalise(params: &Params, pool: &Pool, row: &[f32], out: &mut Vec<f32>) -> RowSums {
    out.clear();
    let (sum, sq) = row.iter().fold((0f64, 0f64), |(s, q), &d| {
        let d = f64::from(d);
        (s + d, q + d * d)
    });
    let e = pool.estimate(row.len(), sum, sq, params.min_null as f64);
    let sd = e.var.sqrt();
    if sd > 0.0 {
        out.extend(row.iter().map(|&d| ((f64::from(d) - e.mean) / sd) as f32));
    } else {
        out.resize(row.len(), 0.0);
    }
    RowSums { n: row.len(), sum, sq }
}
