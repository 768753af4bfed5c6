//! The sequence matcher's running state in the mapper: the frames fed in seq order, their
//! decisions through the look-ahead, sessions, links, the restart's replay and `auto`'s switch
//! to the sparse matcher.

use dejavu_config::SequenceMatcherKind;
use dejavu_index::{Link, Map, MapError};
use dejavu_protocol::LoopClosure;
use dejavu_sequence::{
    AUTO_SPARSE_FROM, Decision, EitherMatcher, Params, SPARSE_CANDIDATES, SeqError,
};

use super::*;

/// The sequence matcher `mapper.sequence_matcher` names (`auto` starts dense).
pub(super) fn matcher_of(
    kind: SequenceMatcherKind,
    params: Params,
) -> Result<EitherMatcher, SeqError> {
    match kind {
        SequenceMatcherKind::Dense | SequenceMatcherKind::Auto => EitherMatcher::dense(params),
        SequenceMatcherKind::Sparse => EitherMatcher::sparse(params),
    }
}

/// Each frame's input for `matcher`, one pass over the map for all of them: its distance row
/// (dense), or its nearest places and descriptor (sparse).
pub(super) fn inputs<'a>(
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
/// nothing and copies nothing), `elapsed` frames after the last one.
pub(super) fn step(
    matcher: &mut EitherMatcher,
    map: &Map,
    input: &Input<'_>,
    (commit, elapsed): (bool, u32),
) -> Result<Decision, LoopError> {
    Ok(match input {
        Input::Row(row) => matcher.step_row(row, commit, elapsed)?,
        Input::Candidates { places, candidates, descriptor } => {
            let distance = |j| map.distance_to(descriptor, j).unwrap_or(f32::NAN);
            matcher.step_candidates(*places, candidates, distance, (commit, elapsed))?
        }
    })
}

impl SequenceState {
    /// Feeds the stored frames of `frames` (increasing, all after `last_fed`) to the matcher
    /// and decides those not stored without taking them in, one pass over the map for all of
    /// their rows; returns their decisions and remembers the stored frames'.
    pub(super) fn feed(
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
        // no line runs from one map session's places into the next's (set when a session
        // begins: the matcher keeps them sorted, without 0)
        let starts = map.session_starts();
        if self.matcher.segments() != starts.strip_prefix(&[0]).unwrap_or(starts) {
            self.matcher.set_segments(starts);
        }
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
                    step(&mut fresh, map, row, (true, 1))?
                } else {
                    step(&mut self.matcher, map, row, (false, 1))?
                };
                let w = Waiter { seq, unstored: f.unstored.map(<[f32]>::to_vec) };
                self.record(map, w, d, places, (false, 1), &mut out);
                continue;
            }
            if other_session {
                self.matcher.reset();
            }
            self.last_session = session;
            let elapsed = self.elapsed(map, seq);
            let d = step(&mut self.matcher, map, row, (true, elapsed))?;
            self.last_fed = Some(seq);
            let w = Waiter { seq, unstored: None };
            self.record(map, w, d, places, (true, elapsed), &mut out);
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
                step(&mut sparse, map, input, (true, self.elapsed(map, seq)))?;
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

    /// The frames elapsed before the stored frame `seq` (`mapper.frame_gaps`).
    fn elapsed(&self, map: &Map, seq: u64) -> u32 {
        if self.stamped_gaps { map.frames_elapsed(seq) } else { 1 }
    }

    /// Hands a frame's causal decision to the look-ahead (`(stored, elapsed)`) and finishes
    /// every decision final now.
    fn record(
        &mut self,
        map: &Map,
        w: Waiter,
        d: Decision,
        places: usize,
        took: (bool, u32),
        out: &mut Vec<LoopClosure>,
    ) {
        let mut done = std::mem::take(&mut self.done);
        self.lookahead.record_elapsed(w, d, places, took, &mut distance_of(map), &mut done);
        for (w, d) in done.drain(..) {
            out.push(self.finish(map, &w, &d));
        }
        self.done = done;
    }

    /// Decides every frame waiting for its look-ahead with the lines as they are.
    pub(super) fn flush(&mut self, map: &Map, out: &mut Vec<LoopClosure>) {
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
    pub(super) fn link(&mut self, map: &Map, l: Link) {
        if let (Some(a), Some(b)) = (map.position(l.seq), map.position(l.to)) {
            self.matcher.link(a, b);
        }
    }

    /// The decision remembered for `seq`.
    pub(super) fn remembered(&self, seq: u64) -> Option<LoopClosure> {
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
