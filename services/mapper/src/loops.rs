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
//! - `"single"`: the nearest older frame, accepted under `mapper.threshold` (the rule of
//!   `dejavu eval`'s single-frame matching); a duplicate is tested again.

use std::collections::VecDeque;

use dejavu_config::{MapperConfig, MatcherKind, SequenceMatcherKind};
use dejavu_index::{Link, Map, MapError};
use dejavu_protocol::{LoopClosure, NO_SEQ, NO_SESSION, PROTOCOL_VERSION, decision, matcher};
use dejavu_sequence::{
    AUTO_SPARSE_FROM, Decision, EitherMatcher, Lookahead, Params, SPARSE_CANDIDATES, SeqError,
    SparseError, Status,
};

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

/// The sequence matcher `mapper.sequence_matcher` names (`auto` starts dense).
fn matcher_of(kind: SequenceMatcherKind, params: Params) -> Result<EitherMatcher, SeqError> {
    match kind {
        SequenceMatcherKind::Dense | SequenceMatcherKind::Auto => EitherMatcher::dense(params),
        SequenceMatcherKind::Sparse => EitherMatcher::sparse(params),
    }
}

/// One frame's input to the matcher: its distance row (dense), or the row's size, its nearest
/// places and the frame's descriptor for the exact distance to any other (sparse).
enum Input<'a> {
    Row(Vec<f32>),
    Candidates { places: usize, candidates: Vec<(usize, f32)>, descriptor: &'a [f32] },
}

/// Each frame's input for `matcher`, one pass over the map for all of them: its distance row
/// (dense), or its nearest places and descriptor (sparse).
fn inputs<'a>(
    matcher: &EitherMatcher,
    map: &Map,
    asked: &[(u64, &'a [f32])],
    exclude_window: u64,
) -> Result<Vec<Input<'a>>, MapError> {
    if !matcher.is_sparse() {
        return Ok(map
            .distance_rows_of(asked, exclude_window)?
            .into_iter()
            .map(Input::Row)
            .collect());
    }
    Ok(map
        .candidate_rows_of(asked, exclude_window, SPARSE_CANDIDATES)?
        .into_iter()
        .zip(asked)
        .map(|(near, &(seq, descriptor))| Input::Candidates {
            places: map.loop_candidates(seq, exclude_window),
            candidates: near.into_iter().map(|n| (n.index, n.distance)).collect(),
            descriptor,
        })
        .collect())
}

/// A frame's decision, taken in (`commit`) or only looked at (the dense matcher's peek commits
/// nothing and copies nothing).
fn step(
    matcher: &mut EitherMatcher,
    map: &Map,
    input: &Input<'_>,
    commit: bool,
) -> Result<Decision, LoopError> {
    Ok(match input {
        Input::Row(row) => matcher.step_row(row, commit)?,
        Input::Candidates { places, candidates, descriptor } => {
            let distance = |j| map.distance_to(descriptor, j).unwrap_or(f32::NAN);
            matcher.step_candidates(*places, candidates, distance, commit)?
        }
    })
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

impl SequenceState {
    /// Feeds the stored frames of `frames` (increasing, all after `last_fed`) to the matcher
    /// and decides those not stored without taking them in, one pass over the map for all of
    /// their rows; returns their decisions and remembers the stored frames'.
    fn feed(
        &mut self,
        map: &Map,
        frames: &[Frame<'_>],
        exclude_window: u64,
    ) -> Result<Vec<LoopClosure>, LoopError> {
        if frames.is_empty() {
            return Ok(Vec::new());
        }
        let mut out = Vec::with_capacity(frames.len());
        if self.sparse_from.is_some_and(|from| map.len() >= from) {
            self.go_sparse(map, exclude_window, &mut out)?;
        }
        // no line runs from one map session's places into the next's
        self.matcher.set_segments(map.session_starts());
        let mut asked = Vec::with_capacity(frames.len());
        for f in frames {
            let d = match f.unstored {
                Some(d) => d,
                None => map.get(f.seq).map(|r| r.descriptor).ok_or(MapError::UnknownSeq {
                    seq: f.seq,
                    len: map.len(),
                    first_last: map.seq_range(),
                })?,
            };
            asked.push((f.seq, d));
        }
        let inputs = inputs(&self.matcher, map, &asked, exclude_window)?;
        for (f, row) in frames.iter().zip(&inputs) {
            let seq = f.seq;
            let session = map.session_of(seq).map(|s| s.id);
            let other_session = self.last_session.is_some() && session != self.last_session;
            if other_session {
                // the session before ends: its frames waiting are decided with its lines
                self.flush(map, &mut out);
            }
            let places = match row {
                Input::Row(r) => r.len(),
                Input::Candidates { places, .. } => *places,
            };
            if f.unstored.is_some() {
                // decided as the next frame would be; the state does not move
                let d = if other_session {
                    let mut fresh = self.matcher.clone();
                    fresh.reset();
                    step(&mut fresh, map, row, true)?
                } else {
                    step(&mut self.matcher, map, row, false)?
                };
                let w = Waiter { seq, unstored: f.unstored.map(<[f32]>::to_vec) };
                self.record(map, w, d, places, false, &mut out);
                continue;
            }
            if other_session {
                self.matcher.reset();
            }
            self.last_session = session;
            let d = step(&mut self.matcher, map, row, true)?;
            self.last_fed = Some(seq);
            self.record(map, Waiter { seq, unstored: None }, d, places, true, &mut out);
        }
        Ok(out)
    }

    /// `auto`'s switch to the sparse matcher: the frames waiting for their look-ahead are
    /// decided with the dense matcher's lines (into `out`), then the sparse matcher takes the
    /// links (the map's and those not yet written) and the last `replay` frames fed, within
    /// their session, as [`Rule::restore`] rebuilds a restarted mapper's (a frame's links once
    /// it is fed; a restart applies them when the frame's look-ahead decides it); their
    /// decisions are not published again.
    fn go_sparse(
        &mut self,
        map: &Map,
        exclude_window: u64,
        out: &mut Vec<LoopClosure>,
    ) -> Result<(), LoopError> {
        let t0 = std::time::Instant::now();
        self.flush(map, out);
        let mut sparse = EitherMatcher::sparse(self.params)?;
        let mut links: Vec<Link> = map.links().iter().chain(&self.unsaved).copied().collect();
        links.sort_by_key(|l| l.seq);
        let mut next = 0;
        let mut link_to = |sparse: &mut EitherMatcher, upto: u64| {
            while let Some(l) = links.get(next).filter(|l| l.seq <= upto) {
                if let (Some(a), Some(b)) = (map.position(l.seq), map.position(l.to)) {
                    sparse.link(a, b);
                }
                next += 1;
            }
        };
        // (a map without sessions is one)
        let last = self.last_fed.and_then(|s| Some((map.position(s)?, session_id(map, s))));
        let seqs: Vec<u64> = match last {
            Some((at, session)) => {
                let start = map.session_range(session).map_or(0, |r| r.start);
                let from = (at + 1).saturating_sub(self.replay).max(start);
                (from..=at).filter_map(|i| map.record_at(i).map(|r| r.seq)).collect()
            }
            None => Vec::new(),
        };
        // as a restart's replay: the links of the frames before the replayed ones first, then
        // each replayed frame's once it is fed
        link_to(&mut sparse, seqs.first().map_or(u64::MAX, |&f| f.saturating_sub(1)));
        for chunk in seqs.chunks(REPLAY_BATCH) {
            let asked: Vec<(u64, &[f32])> =
                chunk.iter().filter_map(|&s| Some((s, map.get(s)?.descriptor))).collect();
            for (input, &(seq, _)) in
                inputs(&sparse, map, &asked, exclude_window)?.iter().zip(&asked)
            {
                step(&mut sparse, map, input, true)?;
                link_to(&mut sparse, seq);
            }
        }
        link_to(&mut sparse, u64::MAX);
        self.matcher = sparse;
        self.sparse_from = None;
        tracing::info!(
            places = map.len(),
            replayed = seqs.len(),
            ms = t0.elapsed().as_millis() as u64,
            "sequence_matcher = \"auto\": the map reached {AUTO_SPARSE_FROM} places, the sparse matcher decides from now on"
        );
        Ok(())
    }

    /// Hands a frame's causal decision to the look-ahead and finishes every decision final now.
    fn record(
        &mut self,
        map: &Map,
        w: Waiter,
        d: Decision,
        places: usize,
        stored: bool,
        out: &mut Vec<LoopClosure>,
    ) {
        let mut done = std::mem::take(&mut self.done);
        self.lookahead.record(w, d, places, stored, &mut distance_of(map), &mut done);
        for (w, d) in done.drain(..) {
            out.push(self.finish(map, &w, &d));
        }
        self.done = done;
    }

    /// Decides every frame waiting for its look-ahead with the lines as they are.
    fn flush(&mut self, map: &Map, out: &mut Vec<LoopClosure>) {
        let mut done = std::mem::take(&mut self.done);
        self.lookahead.flush(&mut distance_of(map), &mut done);
        for (w, d) in done.drain(..) {
            out.push(self.finish(map, &w, &d));
        }
        self.done = done;
    }

    /// A final decision: a stored frame's accepted closure links its places (the map file's
    /// link, for a replayed frame decided before the restart), and is remembered for the
    /// duplicates.
    fn finish(&mut self, map: &Map, w: &Waiter, d: &Decision) -> LoopClosure {
        let seq = w.seq;
        let c = sequence(map, seq, d);
        if w.unstored.is_some() {
            return c;
        }
        if self.decided_to.is_some_and(|last| seq <= last) {
            // replayed, and decided before the restart: its links are in the map file
            while let Some(l) = self.stored.get(self.stored_next).copied() {
                if l.seq > seq {
                    break;
                }
                self.link(map, l);
                self.stored_next += 1;
            }
        } else if let Some(a) = d.accepted()
            && let Some(to) = map.record_at(a.index)
        {
            // an accepted closure between two of the map's places: the matcher's rows are
            // the map's insertion indices, and the stored frame is one of them
            let link = Link { seq, to: to.seq };
            self.link(map, link);
            self.unsaved.push(link);
        }
        if self.recent.len() == self.keep {
            self.recent.pop_front();
        }
        self.recent.push_back(c);
        c
    }

    /// Links the places of `l` in the matcher (a link to a place the map lacks is skipped: the
    /// map checks its links when it loads them).
    fn link(&mut self, map: &Map, l: Link) {
        if let (Some(a), Some(b)) = (map.position(l.seq), map.position(l.to)) {
            self.matcher.link(a, b);
        }
    }

    /// The decision remembered for `seq`.
    fn remembered(&self, seq: u64) -> Option<LoopClosure> {
        let i = self.recent.binary_search_by_key(&seq, |c| c.query_seq).ok()?;
        self.recent.get(i).copied()
    }
}

/// A waiting frame's exact distance to a place of the map (its descriptor, or the stored one).
fn distance_of(map: &Map) -> impl FnMut(&Waiter, usize) -> f32 + '_ {
    |w, place| {
        let own = w.unstored.as_deref().or_else(|| map.get(w.seq).map(|r| r.descriptor));
        own.and_then(|d| map.distance_to(d, place)).unwrap_or(f32::NAN)
    }
}

/// The wire code of a sequence matcher status.
pub fn status_code(s: Status) -> u32 {
    match s {
        Status::Accepted => decision::ACCEPTED,
        Status::LowConfidence => decision::LOW_CONFIDENCE,
        Status::NoSequenceSupport => decision::NO_SEQUENCE_SUPPORT,
        Status::TooFewCandidates => decision::TOO_FEW_CANDIDATES,
    }
}

/// The id of the session `seq` belongs to (0 in a map without sessions).
fn session_id(map: &Map, seq: u64) -> u32 {
    map.session_of(seq).map_or(0, |s| s.id)
}

/// A frame with no place to compare with (every earlier frame inside the exclusion window).
fn nothing_to_match(map: &Map, seq: u64, matcher: u32) -> LoopClosure {
    LoopClosure {
        version: PROTOCOL_VERSION,
        status: decision::INSIDE_EXCLUSION_WINDOW,
        query_seq: seq,
        match_seq: NO_SEQ,
        log_expected_false: f64::INFINITY,
        matcher,
        query_session: session_id(map, seq),
        match_session: NO_SESSION,
        ..Default::default()
    }
}

/// The message of a sequence matcher decision for stored frame `seq`: its row's positions are
/// the map's insertion indices.
pub fn sequence(map: &Map, seq: u64, d: &Decision) -> LoopClosure {
    let Some(c) = d.best else { return nothing_to_match(map, seq, matcher::SEQUENCE) };
    let place = map.record_at(c.index);
    LoopClosure {
        version: PROTOCOL_VERSION,
        status: status_code(d.status),
        query_seq: seq,
        match_seq: place.map_or(NO_SEQ, |r| r.seq),
        distance: c.distance,
        score: c.score,
        confidence: c.confidence,
        log_expected_false: c.log_expected_false,
        velocity: c.velocity,
        length: c.length,
        z: c.z as f32,
        support_z: c.support_z as f32,
        matcher: matcher::SEQUENCE,
        match_stamp_ns: place.map_or(0, |r| r.timestamp_ns),
        query_session: session_id(map, seq),
        match_session: place.map_or(NO_SESSION, |r| r.session),
        ..Default::default()
    }
}

/// The message of the single-frame rule for stored frame `seq` and its nearest older frame.
fn single(
    map: &Map,
    seq: u64,
    nearest: Option<dejavu_index::Match>,
    threshold: f32,
) -> LoopClosure {
    let Some(m) = nearest else { return nothing_to_match(map, seq, matcher::SINGLE) };
    let accepted = m.distance <= threshold;
    LoopClosure {
        version: PROTOCOL_VERSION,
        status: if accepted { decision::ACCEPTED } else { decision::ABOVE_THRESHOLD },
        query_seq: seq,
        match_seq: m.seq,
        distance: m.distance,
        confidence: if accepted { 1.0 } else { 0.0 },
        velocity: 0.0,
        length: 1,
        matcher: matcher::SINGLE,
        match_stamp_ns: m.timestamp_ns,
        query_session: session_id(map, seq),
        match_session: session_id(map, m.seq),
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dejavu_index::MapSpec;
    use dejavu_sequence::SequenceMatcher;

    fn cfg(matcher: &str) -> MapperConfig {
        let text = format!(
            "[source]\nfolders = [\"f\"]\n[model]\nlayers = [\"l\"]\n[mapper]\nlayer = \"l\"\n\
             map_file = \"m\"\nexclude_window = 5\nmatcher = \"{matcher}\"\nthreshold = 0.5\n"
        );
        let mut mapper = dejavu_config::Config::parse(&text, std::path::Path::new("a.toml"))
            .expect("config")
            .mapper;
        // decided at once: batches, duplicates, restarts and sessions of the causal matcher
        // (`ahead` gives the look-ahead's)
        mapper.sequence.lookahead = 0;
        mapper
    }

    /// A route of 60 places driven twice: frame i and i + 60 see the same place, with noise.
    fn route() -> Map {
        laps(2)
    }

    /// The route of [`route`] driven `laps` times: frame i sees place i % 60, with noise.
    fn laps(laps: u64) -> Map {
        drive(laps, 60)
    }

    /// A route of `places` places driven `laps` times, each frame its place plus noise.
    fn drive(laps: u64, places: u64) -> Map {
        let mut m =
            Map::new(MapSpec { model: "m".into(), layer: "l".into(), dim: 32 }).expect("map");
        let mut x = 1u64;
        let mut noise = || {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((x >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        let route: Vec<Vec<f32>> =
            (0..places).map(|_| (0..32).map(|_| noise()).collect()).collect();
        for i in 0..places * laps {
            let mut d: Vec<f32> =
                route[(i % places) as usize].iter().map(|v| v + 0.2 * noise()).collect();
            let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
            d.iter_mut().for_each(|v| *v /= n);
            m.append(i, 1000 + i, &d).expect("append");
        }
        m
    }

    fn stored(seqs: &[u64]) -> Vec<Frame<'static>> {
        seqs.iter().map(|&s| Frame::stored(s)).collect()
    }

    fn all(rule: &mut Rule, map: &Map, seqs: &[u64]) -> Vec<LoopClosure> {
        rule.decide(map, &stored(seqs), 5).expect("decide")
    }

    #[test]
    fn batches_duplicates_and_a_restart_give_the_same_decisions() {
        let map = route();
        let seqs: Vec<u64> = (0..120).collect();
        let mut one = Rule::new(&cfg("sequence"), 256).expect("rule");
        let want: Vec<LoopClosure> = seqs.iter().flat_map(|&s| all(&mut one, &map, &[s])).collect();
        assert!(want.iter().any(|c| c.is_accepted()), "the second pass closes loops");
        let wrong: Vec<(u64, u64)> = want
            .iter()
            .filter(|c| c.is_accepted() && c.query_seq != c.match_seq + 60)
            .map(|c| (c.query_seq, c.match_seq))
            .collect();
        assert!(wrong.is_empty(), "every accepted closure is the true place: {wrong:?}");
        assert_eq!(want[0].status, decision::INSIDE_EXCLUSION_WINDOW);
        // batches of 4, a duplicate in the middle of a batch: fed once, same decisions
        let mut batched = Rule::new(&cfg("sequence"), 256).expect("rule");
        let mut got = Vec::new();
        for c in seqs.chunks(4) {
            got.extend(all(&mut batched, &map, c));
        }
        assert_eq!(got, want);
        let again = all(&mut batched, &map, &[117, 118, 119]);
        assert_eq!(again, want[117..].to_vec(), "duplicates get their first decision");
        // a restart replaying the whole map decides the next frames as the first run did
        let mut restarted = Rule::new(&cfg("sequence"), 256).expect("rule");
        let short = {
            let mut m = Map::new(map.spec().clone()).expect("map");
            for r in map.records().take(100) {
                m.append(r.seq, r.timestamp_ns, r.descriptor).expect("append");
            }
            m
        };
        assert_eq!(restarted.restore(&short, 5, 1000).expect("restore"), (100, 0));
        assert_eq!(all(&mut restarted, &short, &[97, 98, 99]), want[97..100].to_vec());
        assert_eq!(
            all(&mut restarted, &map, &(100..120).collect::<Vec<_>>()),
            want[100..].to_vec()
        );
    }

    /// The route of [`route`] stored as two sessions: "a" drives it once (seqs 0..60), "b"
    /// drives it again (its frame i stored as seq 60 + i).
    fn two_sessions() -> Map {
        let one = route();
        let mut m = Map::new(one.spec().clone()).expect("map");
        m.start_session("a", 0).expect("a");
        for r in one.records().take(60) {
            m.append(r.seq, r.timestamp_ns, r.descriptor).expect("append");
        }
        m.start_session("b", 1).expect("b");
        for r in one.records().skip(60) {
            m.append(r.seq, r.timestamp_ns, r.descriptor).expect("append");
        }
        m
    }

    #[test]
    fn the_sparse_matcher_closes_the_laps_of_a_route_as_the_dense_one_does() {
        let map = laps(4);
        let seqs: Vec<u64> = (0..240).collect();
        let mut dense = Rule::new(&cfg("sequence"), 256).expect("rule");
        let mut sparse_cfg = cfg("sequence");
        sparse_cfg.sequence_matcher = SequenceMatcherKind::Sparse;
        let mut sparse = Rule::new(&sparse_cfg, 256).expect("rule");
        let (mut d_closed, mut s_closed, mut both) = (0, 0, 0);
        for c in seqs.chunks(4) {
            let (d, s) = (all(&mut dense, &map, c), all(&mut sparse, &map, c));
            for (d, s) in d.iter().zip(&s) {
                assert_eq!(s.matcher, matcher::SEQUENCE);
                if s.is_accepted() {
                    assert_eq!(s.query_seq % 60, s.match_seq % 60, "a false closure: {s:?}");
                    s_closed += 1;
                }
                d_closed += usize::from(d.is_accepted());
                both += usize::from(d.is_accepted() && s.is_accepted());
            }
        }
        // a frame that is not stored is decided without moving the state
        let probe = map.get(239).expect("stored").descriptor.to_vec();
        let f = Frame { seq: 239, unstored: Some(&probe) };
        let a = sparse.decide(&map, &[f], 5).expect("decide");
        let b = sparse.decide(&map, &[f], 5).expect("decide");
        assert_eq!(a, b, "peeking twice decides the same");
        assert!(d_closed >= 100, "the dense matcher closes {d_closed}");
        assert!(both * 10 >= d_closed * 9, "sparse {s_closed}, both {both} of {d_closed}");
    }

    /// The rule of `kind`; for `auto`, switching at `sparse_from` places.
    fn rule_of(kind: SequenceMatcherKind, sparse_from: usize) -> Rule {
        let mut c = cfg("sequence");
        c.sequence_matcher = kind;
        let mut rule = Rule::new(&c, 256).expect("rule");
        if let Rule::Sequence(st) = &mut rule
            && st.sparse_from.is_some()
        {
            st.sparse_from = Some(sparse_from);
        }
        rule
    }

    fn runs_sparse(rule: &Rule) -> bool {
        matches!(rule, Rule::Sequence(st) if st.matcher.is_sparse())
    }

    #[test]
    fn auto_runs_the_dense_matcher_until_the_map_is_large_then_the_sparse_one() {
        let full = laps(4);
        let (mut auto, mut dense) =
            (rule_of(SequenceMatcherKind::Auto, 120), rule_of(SequenceMatcherKind::Dense, 0));
        assert!(!runs_sparse(&auto) && !runs_sparse(&dense));
        let mut map = Map::new(full.spec().clone()).expect("map");
        let seqs: Vec<u64> = (0..240).collect();
        let (mut after, mut dense_after) = (0, 0);
        let mut restarted: Option<Rule> = None;
        for chunk in seqs.chunks(4) {
            for r in chunk.iter().filter_map(|&s| full.get(s)) {
                map.append(r.seq, r.timestamp_ns, r.descriptor).expect("append");
            }
            let was_sparse = runs_sparse(&auto);
            let (a, d) = (all(&mut auto, &map, chunk), all(&mut dense, &map, chunk));
            assert_eq!(a.len(), chunk.len());
            // the links written to the map file, as the mapper does
            map.add_links(&auto.take_links()).expect("links");
            if map.len() < 120 {
                assert!(!runs_sparse(&auto));
                assert_eq!(a, d, "below the size auto is the dense matcher");
                continue;
            }
            assert!(runs_sparse(&auto), "switched at {} places", map.len());
            if was_sparse {
                // decides as a mapper restarted on the map at the switch (its links written)
                let r = restarted.as_mut().expect("restarted at the switch");
                assert_eq!(all(r, &map, chunk), a, "as a restart's rebuilt state");
            } else {
                assert_eq!(map.len(), 120, "the switch comes with the frame that reaches the size");
                let mut r = rule_of(SequenceMatcherKind::Auto, 120);
                r.restore(&prefix(&map, 120, map.links()), 5, 1000).expect("restore");
                assert!(runs_sparse(&r), "a mapper restarted on a map of that size");
                restarted = Some(r);
            }
            for (a, d) in a.iter().zip(&d) {
                assert_eq!(a.query_seq, d.query_seq);
                if a.is_accepted() {
                    assert_eq!(a.query_seq % 60, a.match_seq % 60, "a false closure: {a:?}");
                }
                after += usize::from(a.is_accepted());
                dense_after += usize::from(d.is_accepted());
            }
        }
        assert!(dense_after >= 80, "the dense matcher closes {dense_after} of the last 120");
        assert!(
            after * 10 >= dense_after * 9,
            "auto closes {after}, the dense matcher {dense_after}"
        );
        let mut small = rule_of(SequenceMatcherKind::Auto, 1000);
        small.restore(&full, 5, 100).expect("restore");
        assert!(!runs_sparse(&small), "below the size a restart keeps the dense matcher");
    }

    #[test]
    fn a_session_starts_the_matcher_afresh_and_sees_the_whole_earlier_session() {
        let map = two_sessions();
        let w = 108; // more than a session: inside one, nothing may be matched
        let seqs: Vec<u64> = (0..120).collect();
        let mut rule = Rule::new(&cfg("sequence"), 256).expect("rule");
        let got: Vec<LoopClosure> = rule.decide(&map, &stored(&seqs), w).expect("decide");
        // no line runs from a's places into b's
        let Rule::Sequence(st) = &rule else { panic!("the sequence rule") };
        assert_eq!(st.matcher.segments(), &[60]);
        assert!(got[..60].iter().all(|c| c.status == decision::INSIDE_EXCLUSION_WINDOW));
        let closed: Vec<&LoopClosure> = got[60..].iter().filter(|c| c.is_accepted()).collect();
        assert!(closed.len() >= 30, "b closes on a: {} of 60", closed.len());
        assert!(closed.iter().all(|c| c.match_seq + 60 == c.query_seq), "{closed:?}");
        // b's decisions do not depend on a's frames: a fresh matcher fed b's rows alone (and
        // linking its accepted closures' places, as the mapper does) decides the same
        let mut fresh = SequenceMatcher::new(cfg("sequence").sequence).expect("matcher");
        let rows = map.distance_rows(&seqs[60..], w).expect("rows");
        for (c, row) in got[60..].iter().zip(&rows) {
            let d = fresh.push(row).expect("push");
            if let (Some(a), Some(at)) = (d.accepted(), map.position(c.query_seq)) {
                fresh.link(at, a.index);
            }
            assert_eq!(*c, sequence(&map, c.query_seq, &d));
        }
        // the single-frame rule sees the whole older session too
        let mut single = Rule::new(&cfg("single"), 8).expect("rule");
        let s = single.decide(&map, &stored(&[59, 60]), w).expect("decide");
        assert_eq!(s[0].status, decision::INSIDE_EXCLUSION_WINDOW);
        assert_eq!(s[1].match_seq, 0);
        assert!(s[1].cross_session() && (s[1].query_session, s[1].match_session) == (1, 0));
        assert!(!s[0].cross_session() && s[0].match_session == NO_SESSION);
        assert!(closed.iter().all(|c| c.cross_session()));
    }

    #[test]
    fn frames_not_stored_are_decided_and_leave_the_state_as_it_was() {
        // the route of `route`, the robot standing 10 frames at its frame 69 (place 9 of the
        // second pass): those frames (seqs 70..80) are not stored, the rest is (frame i >= 70
        // as seq i + 10)
        let full = route();
        let gone = 70..80u64;
        let mut map = Map::new(full.spec().clone()).expect("map");
        for r in full.records() {
            let seq = if r.seq < 70 { r.seq } else { r.seq + 10 };
            map.append(seq, r.timestamp_ns, r.descriptor).expect("append");
        }
        let still: Vec<Vec<f32>> = gone
            .clone()
            .map(|k| {
                let d = full.get(69).expect("frame").descriptor;
                d.iter()
                    .enumerate()
                    .map(|(i, v)| v + 1e-3 * ((i as u64 * 7 + k) % 5) as f32)
                    .collect()
            })
            .collect();
        let kept: Vec<u64> = map.records().map(|r| r.seq).collect();
        let want = all(&mut Rule::new(&cfg("sequence"), 256).expect("rule"), &map, &kept);
        let frames: Vec<Frame<'_>> = (0..130u64)
            .map(|seq| match gone.contains(&seq) {
                true => Frame { seq, unstored: Some(&still[(seq - 70) as usize]) },
                false => Frame::stored(seq),
            })
            .collect();
        let mut mixed = Rule::new(&cfg("sequence"), 256).expect("rule");
        let mut got = Vec::new();
        for c in frames.chunks(4) {
            let d = mixed.decide(&map, c, 5).expect("decide");
            got.extend(d);
        }
        assert_eq!(got.len(), 130, "every frame is decided");
        let (skipped, stored): (Vec<LoopClosure>, Vec<LoopClosure>) =
            got.into_iter().partition(|c| gone.contains(&c.query_seq));
        assert_eq!(stored, want, "the stored frames' decisions do not see the others");
        let closed: Vec<u64> =
            skipped.iter().filter(|c| c.is_accepted()).map(|c| c.match_seq).collect();
        assert!(closed.len() >= 5 && closed.iter().all(|m| m.abs_diff(9) <= 1), "{closed:?}");
        // the single-frame rule: the nearest older place of the map
        let mut single = Rule::new(&cfg("single"), 8).expect("rule");
        let s = single.decide(&map, &frames[75..76], 5).expect("decide")[0];
        let best = map
            .records()
            .filter(|r| r.seq + 5 < 75)
            .map(|r| (dejavu_sequence::keyframes::distance(&still[5], r.descriptor), r.seq))
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .expect("places");
        assert_eq!(s.match_seq, best.1);
        assert!((f64::from(s.distance) - best.0).abs() < 1e-5);
    }

    #[test]
    fn forgotten_duplicates_are_not_fed_again() {
        let map = route();
        let mut rule = Rule::new(&cfg("sequence"), 8).expect("rule");
        let seqs: Vec<u64> = (0..40).collect();
        all(&mut rule, &map, &seqs);
        let got = rule.decide(&map, &stored(&[3, 39]), 5).expect("decide");
        let seqs: Vec<u64> = got.iter().map(|c| c.query_seq).collect();
        assert_eq!(seqs, [39], "3 was decided before the remembered window");
    }

    #[test]
    fn the_single_rule_reports_the_nearest_and_why() {
        let map = route();
        let mut rule = Rule::new(&cfg("single"), 8).expect("rule");
        let got = all(&mut rule, &map, &[2, 70]);
        assert_eq!((got[0].status, got[0].match_seq), (decision::INSIDE_EXCLUSION_WINDOW, NO_SEQ));
        let nearest = map.nearest_older(70, 5).expect("nn").expect("some");
        assert_eq!((got[1].match_seq, got[1].distance), (nearest.seq, nearest.distance));
        let want =
            if nearest.distance <= 0.5 { decision::ACCEPTED } else { decision::ABOVE_THRESHOLD };
        assert_eq!(got[1].status, want);
        assert_eq!(got[1].matcher, matcher::SINGLE);
    }

    /// The first `n` frames of `map`, with `links`.
    fn prefix(map: &Map, n: usize, links: &[Link]) -> Map {
        let mut m = Map::new(map.spec().clone()).expect("map");
        for r in map.records().take(n) {
            m.append(r.seq, r.timestamp_ns, r.descriptor).expect("append");
        }
        m.add_links(links).expect("links");
        m
    }

    /// The places of the restart test's route: more than four neighbourhoods (`neighbourhood`
    /// 20), so that the null of a place linked to its copies in earlier laps is not empty.
    const ROUTE: u64 = 150;

    /// Each decision: accepted or not, and the route's place it matched. (Which lap's copy of
    /// that place is the best is a near tie, which the residue of a short replay can turn.)
    fn verdicts(c: &[LoopClosure]) -> Vec<(u64, bool, u64)> {
        c.iter().map(|c| (c.query_seq, c.is_accepted(), c.match_seq % ROUTE)).collect()
    }

    /// Each link's frame and the route's place it links to.
    fn places(links: &[Link]) -> Vec<(u64, u64)> {
        links.iter().map(|l| (l.seq, l.to % ROUTE)).collect()
    }

    #[test]
    fn a_restart_keeps_every_link_of_the_map_and_writes_each_once() {
        // six laps, decided in batches of 4 as the mapper does: every accepted closure a link
        let map = drive(6, ROUTE);
        let n = map.len();
        let mut one = Rule::new(&cfg("sequence"), 512).expect("rule");
        let (mut want, mut want_links) = (Vec::new(), Vec::new());
        for c in (0..n as u64).collect::<Vec<_>>().chunks(4) {
            want.extend(all(&mut one, &map, c));
            want_links.extend(one.take_links());
        }
        let accepted: Vec<Link> = want
            .iter()
            .filter(|c| c.is_accepted())
            .map(|c| Link { seq: c.query_seq, to: c.match_seq })
            .collect();
        assert_eq!(want_links, accepted, "one link per accepted closure, in seq order");
        let closed: Vec<usize> = (0..6).map(|lap| per_lap(&want, ROUTE, lap)).collect();
        assert!(closed[1..].iter().all(|&c| c >= 30), "closed per lap: {closed:?}");
        // restarted after 4 laps and 7 frames, replaying 20 frames (far fewer than the map's):
        // the links of the frames not replayed come from the map
        let k = 4 * ROUTE as usize + 7;
        let before: Vec<Link> = want_links.iter().copied().filter(|l| l.seq < k as u64).collect();
        let stored = prefix(&map, k, &before);
        let mut restarted = Rule::new(&cfg("sequence"), 512).expect("rule");
        assert_eq!(restarted.restore(&stored, 5, 20).expect("restore"), (20, before.len()));
        assert_eq!(restarted.take_links(), [], "the replayed frames' links are stored already");
        let (mut got, mut got_links) = (Vec::new(), Vec::new());
        for c in (k as u64..n as u64).collect::<Vec<_>>().chunks(4) {
            got.extend(all(&mut restarted, &map, c));
            got_links.extend(restarted.take_links());
        }
        assert_eq!(verdicts(&got), verdicts(&want[k..]), "the decisions of an unbroken run");
        let after: Vec<Link> = want_links.iter().copied().filter(|l| l.seq >= k as u64).collect();
        assert_eq!(places(&got_links), places(&after));
        // a crash after the last 6 frames were stored, before their loop test: the replay
        // decides them and returns their links, to be written
        let untested: Vec<Link> = before.iter().copied().filter(|l| l.seq < k as u64 - 6).collect();
        let mut crashed = Rule::new(&cfg("sequence"), 512).expect("rule");
        crashed.restore(&prefix(&map, k, &untested), 5, 20).expect("restore");
        assert_eq!(places(&crashed.take_links()), places(&before[untested.len()..]));
    }

    /// Accepted closures in lap `lap` of a route of `places` places.
    fn per_lap(c: &[LoopClosure], places: u64, lap: u64) -> usize {
        c.iter().filter(|c| c.query_seq / places == lap && c.is_accepted()).count()
    }

    /// Every decision from frame `from` on, in batches of 4 as the mapper makes them.
    fn decide_from(rule: &mut Rule, map: &Map, from: usize) -> Vec<LoopClosure> {
        let seqs: Vec<u64> = (from as u64..map.len() as u64).collect();
        seqs.chunks(4).flat_map(|c| all(rule, map, c)).collect()
    }

    #[test]
    fn without_the_maps_links_a_restarted_mappers_later_laps_fade() {
        // a short route (60 places) driven six times: a frame's copies in the earlier laps sit
        // in the null's tail unless the links say they are one place
        let map = laps(6);
        let want = decide_from(&mut Rule::new(&cfg("sequence"), 512).expect("rule"), &map, 0);
        let k = 247;
        let mut forgot = Rule::new(&cfg("sequence"), 512).expect("rule");
        forgot.restore(&prefix(&map, k, &[]), 5, 20).expect("restore");
        let bare = decide_from(&mut forgot, &map, k);
        let (without, with) = (per_lap(&bare, 60, 5), per_lap(&want, 60, 5));
        assert!(
            without + 10 < with,
            "lap 6 closes {without} of 60 without the links, {with} with them"
        );
    }

    /// The mapper's configuration with the sequence matcher's look-ahead.
    fn ahead(lookahead: usize) -> MapperConfig {
        let mut c = cfg("sequence");
        c.sequence.lookahead = lookahead;
        c
    }

    #[test]
    fn a_lookahead_decides_each_frame_once_as_the_offline_matcher_does_whatever_the_batches() {
        let map = laps(3);
        let seqs: Vec<u64> = (0..map.len() as u64).collect();
        // offline: the matcher over the map's rows, each decision through the look-ahead, an
        // accepted closure linking its places when it is made (as `dejavu eval` does)
        let params = ahead(10).sequence;
        let rows = map.distance_rows(&seqs, 5).expect("rows");
        let mut m = SequenceMatcher::new(params).expect("matcher");
        let mut la = Lookahead::new(&params);
        let mut dist = |&i: &usize, j: usize| rows[i][j];
        let (mut done, mut want) = (Vec::new(), Vec::new());
        for (i, row) in rows.iter().enumerate() {
            la.record(i, m.push(row).expect("push"), row.len(), true, &mut dist, &mut done);
            for (i, d) in done.drain(..) {
                if let Some(c) = d.accepted() {
                    m.link(i, c.index);
                }
                want.push(sequence(&map, i as u64, &d));
            }
        }
        la.flush(&mut dist, &mut done);
        want.extend(done.iter().map(|(i, d)| sequence(&map, *i as u64, d)));
        assert_eq!(want.len(), seqs.len());
        let closed = want.iter().filter(|c| c.is_accepted()).count();
        assert!(closed >= 80, "laps 2 and 3 close {closed} of 120");
        // the mapper, batches of 4, a duplicate of a frame still waiting, then its stop
        let mut rule = Rule::new(&ahead(10), 512).expect("rule");
        let mut got = Vec::new();
        for c in seqs.chunks(4) {
            got.extend(all(&mut rule, &map, c));
            let waiting = rule.waiting();
            assert!(waiting.len() <= 10 && waiting.windows(2).all(|w| w[0] < w[1]), "{waiting:?}");
            if let Some(&w) = waiting.first() {
                assert_eq!(all(&mut rule, &map, &[w]), [], "a waiting frame is not decided twice");
            }
        }
        assert_eq!(rule.waiting().len(), 10, "the last 10 frames wait");
        got.extend(rule.flush(&map));
        assert_eq!(got, want, "each frame decided once, as offline");
        let links = rule.take_links();
        let accepted: Vec<Link> = want
            .iter()
            .filter(|c| c.is_accepted())
            .map(|c| Link { seq: c.query_seq, to: c.match_seq })
            .collect();
        assert_eq!(links, accepted);
        // a restart replaying the whole map of its first 150 frames, their links stored: the
        // frames after it are decided as the unbroken run's, the links none twice
        let k = 150;
        let before: Vec<Link> = accepted.iter().copied().filter(|l| l.seq < k - 10).collect();
        let mut restarted = Rule::new(&ahead(10), 512).expect("rule");
        restarted.restore(&prefix(&map, k as usize, &before), 5, 1000).expect("restore");
        assert_eq!(restarted.waiting(), (k - 10..k).collect::<Vec<_>>(), "the replay's last wait");
        let mut after = Vec::new();
        for c in (k..map.len() as u64).collect::<Vec<_>>().chunks(4) {
            after.extend(all(&mut restarted, &map, c));
        }
        after.extend(restarted.flush(&map));
        assert_eq!(after, want[(k - 10) as usize..].to_vec(), "the waiting frames decided later");
        let relinked = restarted.take_links();
        let later: Vec<Link> = accepted.iter().copied().filter(|l| l.seq >= k - 10).collect();
        assert_eq!(relinked, later, "the links the file lacks, each once");
    }
}
