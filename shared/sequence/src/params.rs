//! The matcher's settings, their defaults and their validation.

use serde::{Deserialize, Serialize};

/// A setting refused by [`Params::validate`]: the key, its value and what is wrong with it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key} = {value}: {reason}")]
pub struct ParamError {
    /// The setting's name (as in the `[mapper.sequence]` config section).
    pub key: &'static str,
    /// Its value, as text.
    pub value: String,
    /// What is wrong with it.
    pub reason: &'static str,
}

/// Settings of the online sequence matcher. One set of defaults for every dataset; the reasons
/// for each value are in `docs/algorithms/sequence.md`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// Effective sequence length L, in query frames: a path's score is the exponentially
    /// weighted mean of its frames' normalised distances, the frame k steps back weighted by
    /// `(1 - 1/L)^k`.
    pub length: usize,
    /// Slowest moving velocity searched: reference places advanced per query frame (0.5: the
    /// query traverses at half the reference's frame spacing, e.g. twice the frame rate).
    pub min_velocity: f64,
    /// Fastest velocity searched (2: twice the reference's spacing, or every 2nd frame).
    pub max_velocity: f64,
    /// Spacing of the velocities searched between the two.
    pub velocity_step: f64,
    /// Also search velocity 0: a line that stays on one place while the query stands still.
    pub stop_line: bool,
    /// A candidate is accepted when its confidence is at least this. The confidence is
    /// `exp(-E)`, where E is the expected number of places of this map that would score as
    /// well by chance: 0.99 accepts one false alarm in about a hundred queries that have no
    /// match, whatever the map's size.
    pub min_confidence: f64,
    /// Frames of the recent-support test: the last frames of the best path, weighted
    /// `(1 - 1/support_length)^k` k frames back (a short horizon beside `length`'s long one).
    pub support_length: usize,
    /// The recent frames must support the match: the best path's recent support must lie at
    /// least this many null standard deviations below that of the paths to places outside its
    /// neighbourhood. This is what stops a sequence's closures soon after its loop ends.
    pub min_support_z: f64,
    /// Places within this many positions of the best are the same stretch of the route: they
    /// are left out of the null distribution the best is compared with.
    pub neighbourhood: usize,
    /// Fewest places outside the neighbourhood for any decision (below it: too few candidates).
    pub min_null: usize,
    /// A frame whose row differs from the last moving frame's by less than this fraction of
    /// the recent moving frames' median row change (mean squared) is stationary: the robot
    /// stands still or the camera repeated a frame. It takes that frame's decision and moves
    /// no line. 0 turns the test off.
    pub stationary_ratio: f64,
    /// Decision latency, in frames that move the lines: a frame is decided once the lines have
    /// moved this many frames past it, placed where the best line then passes it
    /// ([`Lookahead`](crate::Lookahead), which the mapper and `dejavu eval` run over the
    /// matcher's decisions; `SequenceMatcher::push` itself is causal). 0 decides each frame at
    /// once.
    pub lookahead: usize,
    /// Shortest line a decision may be accepted on, in frames: a best line shorter than this
    /// is a decision on a few frames (near a single frame's), so it is not accepted and its E
    /// is raised to at least `e^(min_length - line length)`, which ranks it below every
    /// decision on a long enough line. 0 turns the rule off. Default 10, half of `length`
    /// (docs/algorithms/sequence.md, "Minimum line length", has its reason and measured effect).
    pub min_length: usize,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            length: 20,
            min_velocity: 0.5,
            max_velocity: 2.5,
            velocity_step: 0.125,
            stop_line: false,
            min_confidence: 0.99,
            support_length: 3,
            min_support_z: 2.0,
            neighbourhood: 20,
            min_null: 20,
            stationary_ratio: 0.1,
            lookahead: 10,
            min_length: 10,
        }
    }
}

/// Largest accepted `length` and `neighbourhood` (a sequence of a minute at 30 fps and more).
pub const MAX_LENGTH: usize = 10_000;
/// Largest accepted velocity.
pub const MAX_VELOCITY: f64 = 16.0;
/// Most velocities searched.
pub const MAX_LINES: usize = 64;

impl Params {
    /// Refuses values the matcher cannot work with, naming the key.
    pub fn validate(&self) -> Result<(), ParamError> {
        let err = |key, value: String, reason| Err(ParamError { key, value, reason });
        if self.length == 0 || self.length > MAX_LENGTH {
            return err("length", self.length.to_string(), "must be 1..=10000 frames");
        }
        let v = |x: f64| x.is_finite() && (0.0..=MAX_VELOCITY).contains(&x);
        if !v(self.min_velocity) || self.min_velocity <= 0.0 {
            return err("min_velocity", self.min_velocity.to_string(), "must be in (0, 16]");
        }
        if !v(self.max_velocity) || self.max_velocity < self.min_velocity {
            return err(
                "max_velocity",
                self.max_velocity.to_string(),
                "must be in [min_velocity, 16]",
            );
        }
        if !(self.velocity_step.is_finite() && self.velocity_step > 0.0) {
            return err("velocity_step", self.velocity_step.to_string(), "must be > 0");
        }
        if (self.max_velocity - self.min_velocity) / self.velocity_step > MAX_LINES as f64 {
            return err(
                "velocity_step",
                self.velocity_step.to_string(),
                "gives more than 64 velocities between min_velocity and max_velocity",
            );
        }
        if !(self.min_confidence.is_finite() && (0.0..=1.0).contains(&self.min_confidence)) {
            return err(
                "min_confidence",
                self.min_confidence.to_string(),
                "must be a number in [0, 1]",
            );
        }
        if self.support_length == 0 || self.support_length > MAX_LENGTH {
            return err("support_length", self.support_length.to_string(), "must be 1..=10000");
        }
        if !self.min_support_z.is_finite() {
            return err("min_support_z", self.min_support_z.to_string(), "must be a finite number");
        }
        if self.neighbourhood > MAX_LENGTH {
            return err("neighbourhood", self.neighbourhood.to_string(), "must be 0..=10000");
        }
        if self.min_null < 2 {
            return err("min_null", self.min_null.to_string(), "must be at least 2");
        }
        if !(self.stationary_ratio.is_finite() && (0.0..1.0).contains(&self.stationary_ratio)) {
            return err(
                "stationary_ratio",
                self.stationary_ratio.to_string(),
                "must be a number in [0, 1)",
            );
        }
        if self.min_length > MAX_LENGTH {
            return err("min_length", self.min_length.to_string(), "must be 0..=10000 frames");
        }
        if self.lookahead > MAX_LENGTH {
            return err("lookahead", self.lookahead.to_string(), "must be 0..=10000 frames");
        }
        Ok(())
    }

    /// The weight of the previous score in the running score: `1 - 1/length`.
    pub fn decay(&self) -> f64 {
        1.0 - 1.0 / self.length as f64
    }

    /// The velocities searched: 0, then `min_velocity` to `max_velocity` by `velocity_step`.
    pub fn velocities(&self) -> Vec<f64> {
        let mut v = if self.stop_line { vec![0.0] } else { Vec::new() };
        let mut x = self.min_velocity;
        while x <= self.max_velocity + 1e-9 && v.len() <= MAX_LINES {
            v.push(x);
            x += self.velocity_step;
        }
        v
    }

    /// The same for the recent-support score: `1 - 1/support_length`.
    pub fn support_decay(&self) -> f64 {
        1.0 - 1.0 / self.support_length as f64
    }
}
