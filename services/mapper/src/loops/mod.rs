//! The mapper's loop-closure rule (`mapper.matcher`): one decision per stored frame, ready to
//! publish as a [`LoopClosure`] (accepted on `{prefix}/closures`, rejected with its status on
//! `{prefix}/candidates`).
//!
//! - `"sequence"`: the online sequence matcher (dejavu-sequence) fed, in seq order, each
//!   stored frame's exact distance row to the map's places older than the exclusion window
//!   within its session, and every place of the older map sessions (`Map::distance_rows`, one
//!   pass over the map per batch). The first frame of a session starts the matcher's history
//!   afresh (`SequenceMatcher::reset`): a session is a new traversal, so its decisions do not
//!   depend on the frames of the session before it. An accepted closure links the stored
//!   frame's place to its match (`SequenceMatcher::link`: on a route driven many times the
//!   earlier laps at that spot are then not chance places for the null), and the link is kept
//!   in the map file ([`Rule::take_links`], written by the mapper before the closure is
//!   published). Each frame feeds the matcher once: a replayed duplicate gets the decision
//!   recorded when it was first fed. A restarted mapper rebuilds the matcher's state before it
//!   serves ([`Rule::restore`]): every link the map file holds, and the last
//!   `mapper.replay_frames` frames of the map replayed through the matcher. Each decision
//!   passes through the look-ahead (`dejavu_sequence::Lookahead`, `mapper.sequence.lookahead`):
//!   it is final, placed on the best line then, `lookahead` moving frames later, and a
//!   session's end decides its frames still waiting.
//!   With `mapper.sequence_matcher = "sparse"` the matcher is `SparseMatcher`, fed each
//!   frame's 32 nearest places of that row (`Map::candidate_rows_of`) and the frame's exact
//!   distance to any place of it (`Map::distance_to`): the same decisions' kind at a per-frame
//!   cost bounded whatever the map's size (docs/algorithms/sequence.md, "At a million places").
//!   With `"auto"` (the default) the dense matcher runs until the map holds
//!   `dejavu_sequence::AUTO_SPARSE_FROM` places, then the sparse one, once and for good: the
//!   frames waiting for their look-ahead are decided with the dense lines, and the sparse
//!   matcher takes the map's links and the last `mapper.replay_frames` frames fed (as a
//!   restart's replay does) before it decides the next frame. A restarted mapper on a map of
//!   that size starts with the sparse matcher.
//!   With `mapper.frame_gaps = "stamps"` each stored frame is fed with the frames elapsed since
//!   the one stored before it, from the gaps between the map's stamps (`Map::frames_elapsed`),
//!   so that the lines follow frames the camera took and the pipeline never got.
//! - `"single"`: the nearest older frame, accepted under `mapper.threshold` (the rule of
//!   `dejavu eval`'s single-frame matching); a duplicate is tested again.

mod closure;
mod state;
#[cfg(test)]
mod tests;

use std::collections::VecDeque;

use dejavu_config::{FrameGaps, MapperConfig, MatcherKind, SequenceMatcherKind};
use dejavu_index::{Link, Map, MapError};
use dejavu_protocol::LoopClosure;
use dejavu_sequence::{
    AUTO_SPARSE_FROM, Decision, EitherMatcher, Lookahead, Params, SeqError, SparseError,
};

pub use closure::sequence;
use closure::session_id;
use closure::single;
use state::matcher_of;

/// Frames replayed per pass over the map when the state is rebuilt.
const REPLAY_BATCH: usize = 16;

/// Errors of a loop test.
#[derive(Debug, thiserror::Error)]
pub enum LoopError {
    #[error(transparent)]
    Map(#[from] MapError),
    #[error(transparent)]
    Sequence(#[from] SeqError),
    #[error(transparent)]
    Sparse(#[from] SparseError),
}

/// One frame's input to the matcher: its distance row (dense), or the row's size, its nearest
/// places and the frame's descriptor for the exact distance to any other (sparse).
enum Input<'a> {
    Row(Vec<f32>),
    Candidates { places: usize, candidates: Vec<(usize, f32)>, descriptor: &'a [f32] },
}
/// The rule and, for the sequence matcher, its running state.
pub enum Rule {
    /// Nearest older frame under a distance threshold.
    Single { threshold: f32 },
    /// The online sequence matcher.
    Sequence(Box<SequenceState>),
}

/// A frame whose decision waits for the look-ahead (`mapper.sequence.lookahead`).
#[derive(Debug, Clone)]
struct Waiter {
    seq: u64,
    /// The descriptor of a frame that is not stored; `None` for a stored one.
    unstored: Option<Vec<f32>>,
}

/// The sequence matcher's state in the mapper.
pub struct SequenceState {
    matcher: EitherMatcher,
    /// `sequence_matcher = "auto"` while the dense matcher runs: the map size from which the
    /// sparse one takes over.
    sparse_from: Option<usize>,
    /// The matcher's parameters, for the sparse matcher `auto` switches to.
    params: Params,
    /// Frames the switch replays (`mapper.replay_frames`).
    replay: usize,
    /// `mapper.frame_gaps = "stamps"`: each stored frame is fed with the frames elapsed since
    /// the one before, from the map's timestamps (`Map::frames_elapsed`); else 1.
    stamped_gaps: bool,
    /// Frames decided, waiting for `lookahead` frames more (all decided at once with 0).
    lookahead: Lookahead<Waiter>,
    /// The frames the look-ahead has just decided (scratch, kept to reuse its allocation).
    done: Vec<(Waiter, Decision)>,
    /// The seq of the last frame fed to the matcher.
    last_fed: Option<u64>,
    /// The session of the last frame fed: a frame of another session starts the matcher's
    /// history afresh (a new traversal: no line continues across sessions).
    last_session: Option<u32>,
    /// Decisions of the latest frames fed (seq increasing), for the duplicates replayed to a
    /// restarted mapper: at most `keep`.
    recent: VecDeque<LoopClosure>,
    keep: usize,
    /// Links made since the last [`Rule::take_links`], for the map file.
    unsaved: Vec<Link>,
    /// While [`Rule::restore`] replays: the map file's links of the frames replayed (in seq
    /// order, `stored_next` the first not yet applied), and the last frame known to have been
    /// decided before the restart (the map file's last link's): a replayed frame up to it
    /// links what the file says it linked, not what the replay decides.
    stored: Vec<Link>,
    stored_next: usize,
    decided_to: Option<u64>,
}

impl Rule {
    /// The configured rule; `keep` bounds the decisions remembered for duplicates (at least the
    /// frames a restarted mapper may be sent again: the descriptor history and the backlog).
    pub fn new(cfg: &MapperConfig, keep: usize) -> Result<Self, SeqError> {
        Ok(match cfg.matcher {
            MatcherKind::Single => Rule::Single { threshold: cfg.threshold.unwrap_or(0.0) },
            MatcherKind::Sequence => Rule::Sequence(Box::new(SequenceState {
                matcher: matcher_of(cfg.sequence_matcher, cfg.sequence)?,
                sparse_from: (cfg.sequence_matcher == SequenceMatcherKind::Auto)
                    .then_some(AUTO_SPARSE_FROM),
                params: cfg.sequence,
                replay: usize::try_from(cfg.replay_frames()).unwrap_or(usize::MAX),
                stamped_gaps: cfg.frame_gaps == FrameGaps::Stamps,
                lookahead: Lookahead::new(&cfg.sequence),
                done: Vec::new(),
                last_fed: None,
                last_session: None,
                recent: VecDeque::new(),
                keep: keep.max(1),
                unsaved: Vec::new(),
                stored: Vec::new(),
                stored_next: 0,
                decided_to: None,
            })),
        })
    }

    /// Rebuilds the sequence matcher's state from the stored map: links the places of every
    /// link of the map made by a frame before the replayed ones ([`Map::links`]), then feeds
    /// the matcher the last `replay` frames of the map (all of them when the map is shorter),
    /// `REPLAY_BATCH` rows per pass, each replayed frame linking, once fed, what it linked
    /// before the restart (its links in the map) when it was decided then (it is not after the
    /// map's last link), else what its replayed decision accepts (those links are returned by
    /// the next [`Rule::take_links`], to be written: the frame was stored but its loop test
    /// never ran). The links are then those of an unbroken run, each in the map file once.
    /// Nothing is published; the decisions are remembered for the duplicates that follow.
    /// Returns how many frames were replayed and how many links were loaded (0 for the
    /// single-frame rule).
    pub fn restore(
        &mut self,
        map: &Map,
        exclude_window: u64,
        replay: u64,
    ) -> Result<(usize, usize), LoopError> {
        let Rule::Sequence(st) = self else { return Ok((0, 0)) };
        let n = map.len();
        if st.sparse_from.is_some_and(|from| n >= from) {
            st.matcher = EitherMatcher::sparse(st.params)?;
            st.sparse_from = None;
        }
        let from = n.saturating_sub(usize::try_from(replay).unwrap_or(usize::MAX));
        let seqs: Vec<u64> = (from..n).filter_map(|i| map.record_at(i).map(|r| r.seq)).collect();
        let links = map.links();
        let before = seqs.first().map_or(links.len(), |&f| links.partition_point(|l| l.seq < f));
        for l in links.get(..before).unwrap_or_default() {
            st.link(map, *l);
        }
        st.stored = links.get(before..).unwrap_or_default().to_vec();
        st.stored_next = 0;
        st.decided_to = links.last().map(|l| l.seq);
        let replayed = (|| {
            for chunk in seqs.chunks(REPLAY_BATCH) {
                let frames: Vec<Frame<'_>> = chunk.iter().map(|&seq| Frame::stored(seq)).collect();
                st.feed(map, &frames, exclude_window)?;
            }
            Ok::<_, LoopError>(())
        })();
        // the replay's last frames may still wait for their look-ahead: they keep the file's
        // links too when they are decided (every later frame is after the file's last link)
        replayed?;
        Ok((seqs.len(), links.len()))
    }

    /// The links made since the last call (accepted closures of stored frames, with
    /// [`Rule::restore`]'s of frames never decided before), in seq order: what the mapper
    /// writes to the map file ([`dejavu_index::DurableMap::add_links`]) before it publishes
    /// the closures. Always empty for the single-frame rule.
    pub fn take_links(&mut self) -> Vec<Link> {
        match self {
            Rule::Single { .. } => Vec::new(),
            Rule::Sequence(st) => std::mem::take(&mut st.unsaved),
        }
    }

    /// The decisions final now, without the stamps of their frames' headers (`query_stamp_ns`,
    /// `frame_sent_ns`, `sent_ns`, `layer`: the caller's), in the order to publish them: one per
    /// frame of `frames` (arrival order) with the single-frame rule and with the sequence
    /// matcher's `lookahead = 0`; with a look-ahead (default 10), those of the frames (of this
    /// call or earlier ones) whose look-ahead came, seq increasing, the others waiting
    /// ([`Rule::waiting`]). A
    /// duplicate the sequence matcher decided gets its remembered decision; one decided before
    /// the remembered window, or still waiting, gets none here (it is not fed again).
    /// A frame not stored (not a keyframe) is decided against the map as it stands: the
    /// single-frame rule takes its nearest older place, the sequence matcher the decision it
    /// would give the frame without taking it in (`SequenceMatcher::peek`), so the matcher's
    /// state stays a function of the stored frames, which a restart replays.
    pub fn decide(
        &mut self,
        map: &Map,
        frames: &[Frame<'_>],
        exclude_window: u64,
    ) -> Result<Vec<LoopClosure>, LoopError> {
        match self {
            Rule::Single { threshold } => {
                let stored: Vec<u64> =
                    frames.iter().filter(|f| f.unstored.is_none()).map(|f| f.seq).collect();
                let mut nearest = map.nearest_older_many(&stored, exclude_window)?.into_iter();
                let others: Vec<(u64, &[f32])> =
                    frames.iter().filter_map(|f| Some((f.seq, f.unstored?))).collect();
                let mut rows = map.distance_rows_of(&others, exclude_window)?.into_iter();
                Ok(frames
                    .iter()
                    .map(|f| {
                        let m = match f.unstored {
                            None => nearest.next().flatten(),
                            Some(_) => rows.next().and_then(|r| nearest_in(map, &r)),
                        };
                        single(map, f.seq, m, *threshold)
                    })
                    .collect())
            }
            Rule::Sequence(st) => {
                let fresh: Vec<Frame<'_>> = frames
                    .iter()
                    .copied()
                    .filter(|f| f.unstored.is_some() || st.last_fed.is_none_or(|l| f.seq > l))
                    .collect();
                let mut out = Vec::with_capacity(frames.len());
                for f in frames.iter().filter(|f| f.unstored.is_none()) {
                    if st.last_fed.is_some_and(|l| f.seq <= l)
                        && let Some(c) = st.remembered(f.seq)
                    {
                        out.push(c);
                    }
                }
                out.extend(st.feed(map, &fresh, exclude_window)?);
                Ok(out)
            }
        }
    }

    /// The seqs of the frames whose decision waits for the look-ahead, in the order they were
    /// fed (seq increasing but for a frame not stored that was sent again after a restart).
    pub fn waiting(&self) -> Vec<u64> {
        match self {
            Rule::Single { .. } => Vec::new(),
            Rule::Sequence(st) => st.lookahead.waiting_tokens().map(|w| w.seq).collect(),
        }
    }

    /// Decides every frame still waiting for its look-ahead with the lines as they are (the
    /// mapper stops): their decisions, seq increasing, their links for [`Rule::take_links`].
    pub fn flush(&mut self, map: &Map) -> Vec<LoopClosure> {
        match self {
            Rule::Single { .. } => Vec::new(),
            Rule::Sequence(st) => {
                let mut out = Vec::new();
                st.flush(map, &mut out);
                out
            }
        }
    }
}

/// A frame to loop-test: stored in the map, or not stored (not a keyframe) with its descriptor.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// Its seq in the map's numbering.
    pub seq: u64,
    /// The descriptor of a frame that is not stored; `None` for a stored one.
    pub unstored: Option<&'a [f32]>,
}

impl Frame<'_> {
    /// A stored frame.
    pub fn stored(seq: u64) -> Self {
        Frame { seq, unstored: None }
    }
}

/// The nearest place of a distance row (ties: the older), as the single-frame rule reports it.
fn nearest_in(map: &Map, row: &[f32]) -> Option<dejavu_index::Match> {
    let (j, &d) = row.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    let r = map.record_at(j)?;
    Some(dejavu_index::Match { seq: r.seq, timestamp_ns: r.timestamp_ns, distance: d })
}
