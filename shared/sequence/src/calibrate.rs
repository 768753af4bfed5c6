//! Decisions that calibrate themselves: the best sequence score of a frame is compared with the
//! scores of the places that cannot be its match (the null), and the comparison is turned into
//! the expected number of chance places scoring as well (an E-value) and a confidence
//! `exp(-E)` in [0, 1]. Nothing here depends on the data set: the null is the map itself.

use crate::aliases::{Aliases, ranges_outside};
use crate::params::Params;
use crate::pool::Pool;

/// Why a frame's best candidate was accepted or not.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Status {
    /// Accepted: a loop closure.
    Accepted = 0,
    /// The best sequence is not distinctive enough (confidence below `min_confidence`), or its
    /// line is shorter than `min_length` frames.
    LowConfidence = 1,
    /// The sequence is distinctive but its recent frames do not support it (typically the
    /// frames just after a loop ends).
    NoSequenceSupport = 2,
    /// Too few candidate places outside the best's neighbourhood to tell chance from a match
    /// (the start of a single run, a small map).
    TooFewCandidates = 3,
}

impl Status {
    /// Every status, in code order.
    pub const ALL: [Status; 4] = [
        Status::Accepted,
        Status::LowConfidence,
        Status::NoSequenceSupport,
        Status::TooFewCandidates,
    ];

    /// The wire code.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The status of a wire code.
    pub fn from_code(code: u8) -> Option<Status> {
        Status::ALL.into_iter().find(|s| s.code() == code)
    }

    /// A short lower-case name (`accepted`, `low_confidence`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Status::Accepted => "accepted",
            Status::LowConfidence => "low_confidence",
            Status::NoSequenceSupport => "no_sequence_support",
            Status::TooFewCandidates => "too_few_candidates",
        }
    }
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The best candidate of one frame, with everything that went into its decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// Position of the matched place in the frame's distance row.
    pub index: usize,
    /// Raw single-frame Euclidean distance between the frame and that place.
    pub distance: f32,
    /// Sequence score: the weighted mean normalised distance along the best path (lower is
    /// better; 0 is an average place).
    pub score: f32,
    /// How many null standard deviations the score lies below the null's mean.
    pub z: f64,
    /// Natural logarithm of E, the expected number of null places scoring at least as well by
    /// chance (the ranking key: lower is better; finite even where E underflows).
    pub log_expected_false: f64,
    /// `exp(-E)`, in [0, 1].
    pub confidence: f64,
    /// How many null standard deviations the path's recent support (the bias-corrected
    /// weighted mean normalised distance of its last `support_length` frames) lies below that
    /// of the places outside its neighbourhood.
    pub support_z: f64,
    /// Estimated velocity: reference positions advanced per query frame along the path.
    pub velocity: f32,
    /// Frames on the path behind this decision (since it began; at most 65 535).
    pub length: u32,
}

/// One frame's decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// The frame's number: how many rows the matcher had seen before it.
    pub frame: u64,
    /// Accepted or why not.
    pub status: Status,
    /// The best candidate; `None` only when the frame's row was empty.
    pub best: Option<Candidate>,
    /// The frame repeated the last moving frame (the robot stands still,
    /// [`Params::stationary_ratio`](crate::Params::stationary_ratio)): its status and candidate
    /// are that frame's, and no line moved.
    pub stationary: bool,
}

impl Decision {
    /// The accepted candidate, if any.
    pub fn accepted(&self) -> Option<&Candidate> {
        self.best.as_ref().filter(|_| self.status == Status::Accepted)
    }
}

/// The per-place path state a decision reads: sequence scores, velocities and path lengths,
/// one per place of the row.
pub struct PathRow<'a> {
    /// Sequence scores.
    pub score: &'a [f32],
    /// Velocities.
    pub velocity: &'a [f32],
    /// Path lengths.
    pub length: &'a [u32],
    /// Recent-support scores (weighted mean normalised distance over the short horizon,
    /// bias-corrected for young paths).
    pub recent: &'a [f32],
}

/// What a decision carries from frame to frame: the null's score and recent-support statistics
/// of recent frames (see [`Pool`]) and scratch buffers for the tail fit and the null's
/// excluded ranges (and the linked groups' roots behind them).
#[derive(Debug, Clone, Default)]
pub(crate) struct NullState {
    pub null: Pool,
    pub support: Pool,
    tail: Vec<f64>,
    excluded: Vec<(usize, usize)>,
    roots: Vec<u32>,
}

/// `ln Q(z)`, Q the standard normal upper tail, finite for every finite z.
pub fn log_normal_tail(z: f64) -> f64 {
    if z < 8.0 {
        (0.5 * libm::erfc(z / std::f64::consts::SQRT_2)).ln()
    } else {
        // Asymptotic series: Q(z) = φ(z)/z · (1 − 1/z² + 3/z⁴ − ...), error < 1e-5 relative at 8.
        let z2 = z * z;
        -0.5 * z2 - (z * (2.0 * std::f64::consts::PI).sqrt()).ln()
            + (1.0 - 1.0 / z2 + 3.0 / (z2 * z2)).ln()
    }
}

/// Decides one frame from its path row (`distances` are the frame's raw distances). The null's
/// statistics are shrunk towards those of recent frames (`null`, then updated with this
/// frame's, in `state`), so that a frame with few places is judged against more than a handful
/// of scores. The null leaves out the best's neighbourhood and those of the places `aliases`
/// links to a place in it.
pub(crate) fn decide(
    params: &Params,
    frame: u64,
    path: &PathRow<'_>,
    distances: &[f32],
    aliases: &Aliases,
    state: &mut NullState,
) -> Decision {
    let Some(best) = argmin(path.score) else {
        return Decision { frame, status: Status::TooFewCandidates, best: None, stationary: false };
    };
    let places = path.score.len();
    let lo = best.saturating_sub(params.neighbourhood);
    let hi = best.saturating_add(params.neighbourhood).min(places - 1);
    let mut excluded = std::mem::take(&mut state.excluded);
    aliases.excluded((lo, hi), params.neighbourhood, places, &mut excluded, &mut state.roots);
    // The null: every place outside the excluded ranges.
    let (mut n, mut sum, mut sq, mut rsum, mut rsq) = (0usize, 0f64, 0f64, 0f64, 0f64);
    for (s, e) in ranges_outside(&excluded, places) {
        for (&c, &r) in path.score[s..e].iter().zip(&path.recent[s..e]) {
            let (c, r) = (f64::from(c), f64::from(r));
            sum += c;
            sq += c * c;
            rsum += r;
            rsq += r * r;
        }
        n += e - s;
    }
    let c_best = f64::from(path.score[best]);
    let e = state.null.estimate(n, sum, sq, params.min_null as f64);
    state.null.add(n, sum, sq, params.decay());
    let z = standardised(e.mean, e.var, c_best);
    // E: chance matches can only come from the places of this row.
    let log_e = log_expected_false(path.score, &excluded, n, &e, z, &mut state.tail);
    let log_e = short_line(params, path.length[best], log_e);
    state.excluded = excluded;
    let confidence = (-log_e.exp()).exp();
    // The recent support, judged like the score: against the null paths' recent support
    // (which the path search itself biases below 0).
    let es = state.support.estimate(n, rsum, rsq, params.min_null as f64);
    state.support.add(n, rsum, rsq, params.decay());
    let support_z = standardised(es.mean, es.var, f64::from(path.recent[best]));
    let status = status(params, e.support, confidence, support_z);
    let candidate = Candidate {
        index: best,
        distance: distances[best],
        score: path.score[best],
        z,
        log_expected_false: log_e,
        confidence,
        support_z,
        velocity: path.velocity[best],
        length: path.length[best],
    };
    Decision { frame, status, best: Some(candidate), stationary: false }
}

/// `ln E` of a decision whose best line is `length` frames long: as computed when the line is
/// at least [`Params::min_length`] long; for a shorter one at least `min_length - length`
/// (E >= e per missing frame), so that it is not accepted and ranks below every decision on a
/// long enough line.
pub(crate) fn short_line(params: &Params, length: u32, log_e: f64) -> f64 {
    let short = u32::try_from(params.min_length).unwrap_or(u32::MAX).saturating_sub(length);
    if short == 0 { log_e } else { log_e.max(0.0) + f64::from(short) }
}

/// The accept rule on a decision's values: enough values behind the null (`support`: the null's
/// places plus the prior's weight), then the confidence, then the recent support.
pub(crate) fn status(params: &Params, support: f64, confidence: f64, support_z: f64) -> Status {
    if support < params.min_null as f64 {
        Status::TooFewCandidates
    } else if confidence < params.min_confidence {
        Status::LowConfidence
    } else if support_z < params.min_support_z {
        Status::NoSequenceSupport
    } else {
        Status::Accepted
    }
}

/// Fraction of the null whose lower tail is fitted.
pub(crate) const TAIL: f64 = 0.1;
/// Fewest tail values for a fit of the row's own tail.
pub(crate) const MIN_TAIL: usize = 5;
/// The exponential tail of a standard normal beyond its 10 % quantile: the quantile and the
/// mean excess (what a row too small to fit its own tail is given).
pub(crate) const GAUSS_TAIL: (f64, f64) = (1.281_551_6, 0.473_3);

/// `ln E`: the expected number of the `n` null places (outside `excluded`) scoring at least as
/// well as a best lying `z` null deviations below the null's mean. The null's lower tail (its
/// best 10 %, in deviations) is fitted with an exponential (peaks over threshold: quantile u,
/// mean excess β), so that `E = 0.1 · n · exp(−(z − u)/β)` beyond it: scores that are minima
/// over lines have a heavier tail than a normal one, and the fit follows whatever the map's
/// scores do. A null of fewer than 50 places gets the normal tail's u and β.
fn log_expected_false(
    score: &[f32],
    excluded: &[(usize, usize)],
    n: usize,
    e: &crate::pool::Estimate,
    z: f64,
    tail: &mut Vec<f64>,
) -> f64 {
    if !z.is_finite() {
        return -1e300;
    }
    let places = n.max(1) as f64;
    let k = (n as f64 * TAIL).floor() as usize;
    let sd = e.var.sqrt();
    let (u, beta) = if k >= MIN_TAIL && sd > 0.0 {
        tail.clear();
        for (s, end) in ranges_outside(excluded, score.len()) {
            tail.extend(score[s..end].iter().map(|&c| (e.mean - f64::from(c)) / sd));
        }
        // The k most distinctive null places (largest deviation below the mean).
        let cut = tail.len() - k;
        tail.select_nth_unstable_by(cut, |a, b| a.total_cmp(b));
        let top = &tail[cut..];
        let u = top.iter().copied().fold(f64::INFINITY, f64::min);
        let beta = top.iter().map(|t| t - u).sum::<f64>() / k as f64;
        (u, beta.max(1e-6))
    } else {
        GAUSS_TAIL
    };
    // Beyond u the fitted tail; inside it the same line, which only ranks low confidences.
    (places * TAIL).ln() - (z - u) / beta
}

/// How many standard deviations `x` lies below `mean` (∞ below a spread of 0, else 0).
pub(crate) fn standardised(mean: f64, var: f64, x: f64) -> f64 {
    let sd = var.sqrt();
    if sd > 0.0 {
        (mean - x) / sd
    } else if x < mean {
        f64::INFINITY
    } else {
        0.0
    }
}

/// Index of the smallest value (the first of equal ones).
fn argmin(v: &[f32]) -> Option<usize> {
    let mut best: Option<(usize, f32)> = None;
    for (j, &c) in v.iter().enumerate() {
        if best.is_none_or(|(_, b)| c < b) {
            best = Some((j, c));
        }
    }
    best.map(|(j, _)| j)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_tail_matches_known_values_and_stays_finite() {
        // Q(0) = 0.5, Q(1.96) = 0.0249979, Q(5) = 2.8665e-7, Q(10) = 7.6199e-24.
        for (z, q) in [(0.0, 0.5), (1.96, 0.024_997_9), (5.0, 2.866_5e-7), (10.0, 7.619_9e-24)] {
            let got = log_normal_tail(z).exp();
            assert!((got / q - 1.0).abs() < 1e-4, "Q({z}) = {got}, expected {q}");
        }
        // Continuous across the switch to the asymptotic series, finite far out.
        let (a, b) = (log_normal_tail(8.0 - 1e-9), log_normal_tail(8.0));
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        assert!(log_normal_tail(1e6).is_finite());
    }

    #[test]
    fn status_codes_round_trip() {
        for s in Status::ALL {
            assert_eq!(Status::from_code(s.code()), Some(s));
        }
        assert_eq!(Status::from_code(200), None);
    }
}
