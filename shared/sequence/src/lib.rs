//! # dejavu-sequence
//!
//! Online sequence matching for loop-closure detection: a robot's frames come in order, so a
//! revisit is a *sequence* of frames that match a sequence of places, not one lucky frame.
//! [`SequenceMatcher`] takes one row of Euclidean distances per query frame (to a reference
//! traversal, or to the map's earlier places) and decides, causally and in time linear in the
//! map, whether the frame closes a loop and with which place:
//!
//! - each row is normalised to z-scores (what counts is how much closer a place is than the
//!   average place, which removes a frame's overall offset under lighting change);
//! - a path's score is the exponentially weighted mean of its normalised distances over about
//!   `length` frames, along straight lines of velocities 0 and `min_velocity..=max_velocity`
//!   places per frame (SeqSLAM's trajectories: stops, slower
//!   and faster traversals, dropped frames), and a path may begin at any frame;
//! - the decision calibrates itself ([`calibrate`]): the best score is compared with the scores
//!   of every place outside its neighbourhood, giving the expected number of places that
//!   would score as well by chance and a confidence in [0, 1], and the current frame must
//!   itself look like the place;
//! - places the map already knows to be one (an accepted closure between two of its places,
//!   [`SequenceMatcher::link`]) are not chance for each other: on a route driven many times the
//!   earlier laps at the same spot stay out of the null;
//! - a frame that repeats the last moving one (the robot stands still) takes its decision and
//!   moves no line, so stops cost nothing;
//! - with a look-ahead ([`Lookahead`], `Params::lookahead`) a frame is decided a few frames
//!   late, placed by the best line then, which covers it from both sides;
//! - [`keyframes`] decides which frames become places of the map at all: a frame is stored only
//!   when it differs enough from the last stored place, so a robot that stands still adds
//!   nothing (docs/algorithms/keyframes.md).
//!
//! The algorithm, the ideas taken from SeqSLAM and its successors, and the reasons for the
//! defaults are in `docs/algorithms/sequence.md`.
#![warn(missing_docs)]

mod aliases;
pub mod calibrate;
mod either;
mod hypotheses;
pub mod keyframes;
mod lines;
mod lookahead;
mod matcher;
mod params;
mod pool;
pub mod reference;
mod segments;
mod sparse;
mod stationary;
mod windows;

pub use calibrate::{Candidate, Decision, Status};
pub use either::EitherMatcher;
pub use keyframes::{KeyframeRule, Keyframes};
pub use lookahead::Lookahead;
pub use matcher::{SeqError, SequenceMatcher};
pub use params::{MAX_LENGTH, MAX_LINES, MAX_VELOCITY, ParamError, Params};
pub use sparse::{AUTO_SPARSE_FROM, SPARSE_CANDIDATES, SparseError, SparseMatcher};
