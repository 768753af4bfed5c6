//! A bounded look-ahead ([`Params::lookahead`](crate::Params::lookahead)): a frame's decision
//! is made once the lines have moved `lookahead` frames past it, from the best line then,
//! traced back to the frame.
//!
//! A line's evidence lies behind its end, so the place a causal decision names (the line's
//! end) trails the true one wherever the speed changed within the line, and a frame at a
//! loop's start has almost no line behind it. `lookahead` frames later the best line covers the
//! frame from both sides: its place for the frame is `index - velocity · k` (k the line moves
//! since the frame), and its score and confidence are those of the longer line. A frame the
//! best line does not cover from both sides (fewer of the line's frames before it than after
//! it: a line begun after it, or the frame near its start; or a place traced back out of the
//! frame's row) keeps its own causal decision. Decisions come out in frame order, `lookahead` moving frames
//! late: that is the decision latency (docs/algorithms/sequence.md, Look-ahead).
//!
//! A traced decision's recent support is the frame's own: the later line's support is that of
//! its end, `k` frames on, which says whether the loop still goes on there, not whether it did
//! at the frame. So a traced frame the later line's support rejects is accepted when its own
//! causal decision had the support, on the same stretch (within `neighbourhood` places of the
//! place traced back).

use std::collections::VecDeque;

use crate::Params;
use crate::calibrate::{Decision, Status};

/// A frame waiting for its decision.
#[derive(Debug, Clone)]
struct Waiting<T> {
    token: T,
    /// Its causal decision: the final one when the later line does not reach it.
    causal: Decision,
    /// Line moves up to and including this frame's position.
    at: u64,
    /// Frames elapsed over those moves (the lines' travel, in frames: a frame after a drop
    /// counts the frames it stands for).
    at_travel: u64,
    /// Places of its row: a traced-back place must be one of them.
    places: usize,
    /// Frames recorded before it.
    arrived: u64,
}

/// Frames whose decisions wait for `lookahead` line moves, each with the caller's token (a
/// frame's header, its seq). With `lookahead` 0 every decision is final at once, unchanged.
#[derive(Debug, Clone)]
pub struct Lookahead<T> {
    frames: u64,
    /// The support a frame's own causal decision needs ([`Params::min_support_z`]).
    min_support_z: f64,
    /// How far from the traced place that decision may lie ([`Params::neighbourhood`]).
    neighbourhood: usize,
    /// Line moves so far: stored frames that moved the lines (not stationary).
    moves: u64,
    /// The frames elapsed over those moves (`SequenceMatcher::push_elapsed`).
    travel: u64,
    /// Frames recorded so far, of every kind.
    arrivals: u64,
    /// The decision of the last frame that moved the lines.
    latest: Option<Decision>,
    waiting: VecDeque<Waiting<T>>,
}

impl<T> Lookahead<T> {
    /// A look-ahead of `params.lookahead` line moves, its support test `params`'.
    pub fn new(params: &Params) -> Self {
        Lookahead {
            frames: params.lookahead as u64,
            min_support_z: params.min_support_z,
            neighbourhood: params.neighbourhood,
            moves: 0,
            travel: 0,
            arrivals: 0,
            latest: None,
            waiting: VecDeque::new(),
        }
    }

    /// Frames waiting for their decision (fewer than `2 · lookahead`).
    pub fn waiting(&self) -> usize {
        self.waiting.len()
    }

    /// The tokens of the frames waiting, oldest first.
    pub fn waiting_tokens(&self) -> impl Iterator<Item = &T> + '_ {
        self.waiting.iter().map(|w| &w.token)
    }

    /// Takes a frame's causal decision (`SequenceMatcher::push`, or `peek` for a frame not
    /// stored: `stored` false) and the length of its distance row, and appends to `out` every
    /// frame whose decision is final now, oldest first: the lines moved `lookahead` frames past
    /// it, or `2 · lookahead` frames of any kind came after it (a robot that stops waits no
    /// longer, and a frame traced back fewer moves is placed as far as the line reaches). A
    /// frame whose row holds no place, with no frame waiting before it, is final at once: no
    /// line could place it anywhere. `distance(token, place)` gives a
    /// frame's raw distance to a place, for a decision traced back to another place than its
    /// own row's best. Only stored frames move the look-ahead (a restart replays those alone).
    pub fn record(
        &mut self,
        token: T,
        causal: Decision,
        places: usize,
        stored: bool,
        distance: &mut impl FnMut(&T, usize) -> f32,
        out: &mut Vec<(T, Decision)>,
    ) {
        self.record_elapsed(token, causal, places, (stored, 1), distance, out);
    }

    /// [`Lookahead::record`] of a frame that came `elapsed` frames after the last one
    /// (`SequenceMatcher::push_elapsed`): a later line traces back to it by its velocity times
    /// the frames elapsed since, not the moves. The look-ahead's wait still counts moves.
    pub fn record_elapsed(
        &mut self,
        token: T,
        causal: Decision,
        places: usize,
        (stored, elapsed): (bool, u32),
        distance: &mut impl FnMut(&T, usize) -> f32,
        out: &mut Vec<(T, Decision)>,
    ) {
        let moved = !causal.stationary;
        if self.frames == 0 {
            out.push((token, causal));
            return;
        }
        let at = self.moves + u64::from(moved);
        let at_travel = self.travel + if moved { u64::from(elapsed) } else { 0 };
        if stored && moved {
            self.moves += 1;
            self.travel += u64::from(elapsed);
            self.latest = Some(causal);
        }
        if places == 0 && self.waiting.is_empty() {
            // no place to trace it back to, and no frame before it to wait for: final now (a
            // single run's frames inside the exclusion window, a first session's)
            self.arrivals += 1;
            out.push((token, causal));
            return;
        }
        self.waiting.push_back(Waiting {
            token,
            causal,
            at,
            at_travel,
            places,
            arrived: self.arrivals,
        });
        self.arrivals += 1;
        while self.waiting.front().is_some_and(|w| {
            self.moves >= w.at + self.frames || self.arrivals >= w.arrived + 2 * self.frames
        }) {
            let w = self.waiting.pop_front().expect("front checked");
            out.push(self.decide(w, distance));
        }
    }

    /// Decides every waiting frame with the lines as they are (at the end of a traversal, before
    /// [`SequenceMatcher::reset`](crate::SequenceMatcher::reset) or a stop), oldest first, and
    /// forgets the lines' moves.
    pub fn flush(
        &mut self,
        distance: &mut impl FnMut(&T, usize) -> f32,
        out: &mut Vec<(T, Decision)>,
    ) {
        while let Some(w) = self.waiting.pop_front() {
            out.push(self.decide(w, distance));
        }
        self.moves = 0;
        self.travel = 0;
        self.arrivals = 0;
        self.latest = None;
    }

    /// A waiting frame's decision from the latest line, traced back over the frames elapsed in
    /// the `moves - at` moves since.
    fn decide(&self, w: Waiting<T>, distance: &mut impl FnMut(&T, usize) -> f32) -> (T, Decision) {
        let k = self.moves.saturating_sub(w.at);
        let traced = self.latest.filter(|_| k > 0).and_then(|now| {
            let c = now.best?;
            if u64::from(c.length) <= 2 * k {
                return None; // fewer of the line's frames before the frame than after it
            }
            let travelled = self.travel.saturating_sub(w.at_travel);
            let place = (c.index as f64 - f64::from(c.velocity) * travelled as f64).round();
            if !(0.0..w.places as f64).contains(&place) {
                return None;
            }
            let index = place as usize;
            let mut best = crate::Candidate { index, distance: distance(&w.token, index), ..c };
            let mut status = now.status;
            let own = w.causal.best.filter(|o| {
                o.support_z >= self.min_support_z && o.index.abs_diff(index) <= self.neighbourhood
            });
            if let (Status::NoSequenceSupport, Some(o)) = (status, own) {
                status = Status::Accepted;
                best.support_z = o.support_z;
            }
            Some(Decision { frame: w.causal.frame, best: Some(best), status, ..now })
        });
        let mut d = traced.unwrap_or(w.causal);
        d.stationary = w.causal.stationary;
        (w.token, d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Candidate, Status};

    fn decision(frame: u64, index: usize, velocity: f32, length: u32) -> Decision {
        Decision {
            frame,
            status: Status::Accepted,
            best: Some(Candidate {
                index,
                distance: 0.0,
                score: -1.0,
                z: 5.0,
                log_expected_false: -10.0 - frame as f64,
                confidence: 1.0,
                support_z: 3.0,
                velocity,
                length,
            }),
            stationary: false,
        }
    }

    fn ahead(lookahead: usize) -> Params {
        Params { lookahead, ..Params::default() }
    }

    fn run(lookahead: usize, frames: &[(Decision, bool)]) -> Vec<(u64, Decision)> {
        let mut la = Lookahead::new(&ahead(lookahead));
        let mut out = Vec::new();
        let mut dist = |t: &u64, p: usize| (*t * 1000 + p as u64) as f32;
        for (d, stored) in frames {
            la.record(d.frame, *d, 50, *stored, &mut dist, &mut out);
        }
        la.flush(&mut dist, &mut out);
        out
    }

    #[test]
    fn no_lookahead_passes_every_decision_through_at_once() {
        let mut la = Lookahead::new(&ahead(0));
        let mut out = Vec::new();
        la.record(7u64, decision(7, 3, 1.0, 4), 10, true, &mut |_, _| f32::NAN, &mut out);
        assert_eq!(out, vec![(7, decision(7, 3, 1.0, 4))]);
        assert_eq!(la.waiting(), 0);
    }

    #[test]
    fn a_frame_is_placed_on_the_line_found_lookahead_moves_later() {
        // frames 0..6 on a line of velocity 2 from place 0; frames 0 and 1 each, alone, best
        // at a wrong place (40, 41)
        let frames: Vec<(Decision, bool)> = (0..6)
            .map(|t| {
                let own = if t < 2 { 40 + t as usize } else { 2 * t as usize };
                (decision(t, own, 2.0, t as u32 + 5), true)
            })
            .collect();
        let out = run(2, &frames);
        let places: Vec<usize> = out.iter().map(|(_, d)| d.best.unwrap().index).collect();
        assert_eq!(places, vec![0, 2, 4, 6, 8, 10], "traced back along the line");
        assert!(out.iter().enumerate().all(|(t, (tok, d))| *tok == t as u64 && d.frame == *tok));
        // frame 1, decided at frame 3: the latest line's score, its own distance to place 2
        let (_, d1) = out[1];
        assert_eq!(d1.best.unwrap().log_expected_false, -13.0);
        assert_eq!(d1.best.unwrap().distance, 1002.0);
    }

    #[test]
    fn a_frame_the_later_line_does_not_cover_from_both_sides_keeps_its_own_decision() {
        // frame 0's own decision; from frame 1 on a new line begins (length 1, 2, ...)
        let mut frames = vec![(decision(0, 30, 1.0, 9), true)];
        frames.extend((1..6).map(|t| (decision(t, t as usize, 1.0, t as u32), true)));
        let out = run(2, &frames);
        assert_eq!(out[0].1, decision(0, 30, 1.0, 9), "line of frame 2 began after frame 0");
        assert_eq!(out[1].1, decision(1, 1, 1.0, 1), "frame 1 is the start of frame 3's line");
        assert_eq!(out[2].1, decision(2, 2, 1.0, 2), "frame 2: 2 of frame 4's line before it");
        let traced = out[3].1.best.unwrap();
        assert_eq!((traced.index, traced.length), (3, 5), "frame 3: 3 before it, 2 after");
    }

    #[test]
    fn stationary_and_unstored_frames_wait_without_moving_the_lines() {
        let mut stop = decision(1, 1, 1.0, 20);
        stop.stationary = true;
        let frames = [
            (decision(0, 0, 1.0, 20), true),
            (stop, true),
            (decision(2, 1, 1.0, 20), false), // a peek: at the next stored frame's position
            (decision(3, 1, 1.0, 20), true),
            (decision(4, 2, 1.0, 20), true),
            (decision(5, 3, 1.0, 20), true),
            (decision(6, 4, 1.0, 20), true),
        ];
        let mut la = Lookahead::new(&ahead(3));
        let mut out = Vec::new();
        let mut dist = |_: &u64, _: usize| 0.5;
        for (d, stored) in &frames[..5] {
            la.record(d.frame, *d, 50, *stored, &mut dist, &mut out);
        }
        assert!(out.is_empty(), "three moves so far: frame 0 is two moves old");
        la.record(5, frames[5].0, 50, true, &mut dist, &mut out);
        let toks: Vec<u64> = out.iter().map(|(t, _)| *t).collect();
        assert_eq!(toks, vec![0, 1], "the stop sits at frame 0's position");
        assert!(out[1].1.stationary);
        assert_eq!(out[1].1.best.unwrap().index, 0);
        la.record(6, frames[6].0, 50, true, &mut dist, &mut out);
        let toks: Vec<u64> = out.iter().map(|(t, _)| *t).collect();
        assert_eq!(toks, vec![0, 1, 2, 3], "the peek sits at the next stored frame's position");
        assert_eq!(la.waiting(), 3);
    }

    #[test]
    fn a_robot_that_stops_waits_twice_the_lookahead_in_frames_at_most() {
        let mut la = Lookahead::new(&ahead(2));
        let mut out = Vec::new();
        let mut dist = |_: &u64, _: usize| 0.5;
        la.record(0u64, decision(0, 7, 1.0, 9), 50, true, &mut dist, &mut out);
        let mut stop = decision(0, 7, 1.0, 9);
        stop.stationary = true;
        for t in 1..4 {
            la.record(t, Decision { frame: t, ..stop }, 50, true, &mut dist, &mut out);
        }
        assert_eq!(out.len(), 1, "four frames came: frame 0 is decided, with no move");
        assert_eq!(out[0], (0, decision(0, 7, 1.0, 9)));
        assert_eq!(la.waiting(), 3);
    }

    #[test]
    fn a_traced_frame_takes_its_own_support_on_the_same_stretch() {
        // frames 0..8 on a line of velocity 1; the line's end loses its recent support from
        // frame 4 on (a loop that ends, or a few poor frames), frame 1's own decision had
        // none, frame 2's own decision lay on another stretch
        let frames: Vec<(Decision, bool)> = (0..8u64)
            .map(|t| {
                let mut d = decision(t, t as usize + 10, 1.0, t as u32 + 20);
                let b = d.best.as_mut().expect("best");
                if t >= 4 {
                    d.status = Status::NoSequenceSupport;
                    b.support_z = 0.5;
                }
                if t == 1 {
                    b.support_z = 1.0;
                }
                if t == 2 {
                    b.index = 40;
                }
                (d, true)
            })
            .collect();
        let out = run(3, &frames);
        let status: Vec<Status> = out.iter().map(|(_, d)| d.status).collect();
        use Status::{Accepted as A, NoSequenceSupport as N};
        // frames 0, 3: traced from frames 3-7's unsupported ends, supported themselves;
        // frames 4-7: unsupported at their own time too
        assert_eq!(status, [A, N, N, A, N, N, N, N]);
        let (_, d0) = out[0];
        assert_eq!(d0.best.unwrap().support_z, 3.0, "frame 0's own support");
        assert_eq!(d0.best.unwrap().index, 10);
    }

    #[test]
    fn a_frame_is_traced_back_by_the_frames_elapsed_not_the_moves() {
        let mut la = Lookahead::new(&ahead(3));
        let (mut out, mut dist) = (Vec::new(), |_: &u64, _: usize| 0.5);
        // frames 0-3, each two frames after the one before (one dropped between), on a line of
        // velocity 1: two places a frame
        for t in 0..4u64 {
            let d = decision(t, 10 + 2 * t as usize, 1.0, 20);
            la.record_elapsed(t, d, 50, (true, 2), &mut dist, &mut out);
        }
        // three moves on, frame 0 is traced from place 16 back over 6 frames elapsed (3 moves
        // would place it at 13)
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].1.best.expect("traced").index, 10);
    }

    #[test]
    fn a_frame_with_no_place_and_none_waiting_before_it_is_final_at_once() {
        let mut la = Lookahead::new(&ahead(3));
        let mut out = Vec::new();
        let mut dist = |_: &u64, _: usize| 0.5;
        let empty = |t: u64| Decision {
            frame: t,
            status: Status::TooFewCandidates,
            best: None,
            stationary: false,
        };
        // a single run's first frames: rows of no place, each out as it comes
        for t in 0..4 {
            la.record(t, empty(t), 0, true, &mut dist, &mut out);
            assert_eq!(out.len(), t as usize + 1, "frame {t} at once");
            assert_eq!(la.waiting(), 0);
        }
        // a frame with places waits; an empty one after it waits its turn (frame order)
        la.record(4, decision(4, 0, 1.0, 5), 1, true, &mut dist, &mut out);
        la.record(5, empty(5), 0, true, &mut dist, &mut out);
        assert_eq!((out.len(), la.waiting()), (4, 2));
        la.flush(&mut dist, &mut out);
        let toks: Vec<u64> = out.iter().map(|(t, _)| *t).collect();
        assert_eq!(toks, vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(out[0].1, empty(0), "its own decision, unchanged");
    }

    #[test]
    fn a_place_traced_out_of_the_frames_row_keeps_its_own_decision() {
        let mut la = Lookahead::new(&ahead(1));
        let mut out = Vec::new();
        let mut dist = |_: &u64, _: usize| 0.5;
        la.record(0u64, decision(0, 3, 1.0, 5), 5, true, &mut dist, &mut out);
        // velocity 0.5 traces frame 0 to place 6 - 0.5 = 5.5 -> 6, not a place of its 5
        la.record(1u64, decision(1, 6, 0.5, 6), 7, true, &mut dist, &mut out);
        assert_eq!(out, vec![(0, decision(0, 3, 1.0, 5))]);
    }
}
