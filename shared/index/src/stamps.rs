//! The frames elapsed before a stored frame, read from the stored stamps: a frame `k` stamp
//! periods after the frame stored before it in its session comes after `k − 1` frames that were
//! never stored (dropped on the way, lost by a recorder). Meaningful where the stamps are
//! capture times (a bag's header stamps, a video's presentation times), not read times (an
//! image folder's). The mapper's `mapper.frame_gaps = "stamps"` feeds these to the sequence
//! matcher (docs/algorithms/sequence.md, "Frames known to be dropped"); `dejavu map info` sums
//! them per session, `dejavu bag info --stamps` per topic ([`stamp_gaps`]). Read from the
//! records alone, so a reloaded map gives what the live one did.

use crate::map::Map;

/// Stamp differences before a frame, within its session, whose median is its period.
pub const STAMP_PERIODS: usize = 32;

/// With fewer differences than this the period is not known yet: the frame counts 1.
pub const MIN_STAMP_PERIODS: usize = 8;

/// The most frames one gap counts: a longer one is a pause of the recording rather than a run
/// of drops, and a sequence matcher's line moved further than that has left its evidence.
pub const MAX_GAP: u32 = 16;

/// A session's stamps ([`Map::stamp_gaps`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StampGaps {
    /// The median difference between consecutive stored stamps (ns); `None` below two records.
    pub period_ns: Option<u64>,
    /// Frames the stamps say were never stored: the sum of [`Map::frames_elapsed`] − 1.
    pub missing: u64,
}

impl Map {
    /// Frames elapsed before the stored frame `seq`: its stamp's distance from the frame stored
    /// before it, in periods (the median of the session's previous [`STAMP_PERIODS`]
    /// differences), rounded and kept to `1..=MAX_GAP`; 1 for a session's first frames (fewer
    /// than [`MIN_STAMP_PERIODS`] differences before it), a frame the map lacks, a period of 0
    /// or a stamp that goes back.
    pub fn frames_elapsed(&self, seq: u64) -> u32 {
        let Some(at) = self.position(seq) else { return 1 };
        let id = self.session_of(seq).map_or(0, |s| s.id);
        let start = self.session_range(id).map_or(0, |r| r.start);
        elapsed_at(&|i| self.record_at(i).map(|r| r.timestamp_ns), at, start)
    }

    /// The stamps of session `id` (0: the whole of a map without sessions): their median period
    /// and the frames they say were never stored. `None` for a session the map does not have.
    pub fn stamp_gaps(&self, id: u32) -> Option<StampGaps> {
        let whole = (id == 0 && self.sessions().is_empty()).then(|| 0..self.len());
        let rows = self.session_range(id).or(whole)?;
        let stamps: Vec<u64> =
            rows.filter_map(|i| self.record_at(i)).map(|r| r.timestamp_ns).collect();
        Some(stamp_gaps(&stamps))
    }
}

/// The median period and the frames missing of one traversal's stamps, in order (as
/// [`Map::stamp_gaps`] for a session: a bag topic's header stamps, say).
pub fn stamp_gaps(stamps: &[u64]) -> StampGaps {
    let stamp = |i: usize| stamps.get(i).copied();
    let mut diffs: Vec<u64> = (1..stamps.len()).filter_map(|i| step(&stamp, i)).collect();
    diffs.sort_unstable();
    let period_ns = diffs.get(diffs.len() / 2).copied();
    let missing = (0..stamps.len()).map(|i| u64::from(elapsed_at(&stamp, i, 0)) - 1).sum();
    StampGaps { period_ns, missing }
}

/// [`Map::frames_elapsed`] of the frame at index `at` of a traversal starting at `start`,
/// `stamp(i)` the stamp of the frame at index `i`.
fn elapsed_at(stamp: &dyn Fn(usize) -> Option<u64>, at: usize, start: usize) -> u32 {
    let from = at.saturating_sub(STAMP_PERIODS).max(start + 1);
    // on the stack: the mapper asks once per stored frame
    let mut buf = [0u64; STAMP_PERIODS];
    let mut n = 0;
    for d in (from..at).filter_map(|i| step(stamp, i)) {
        buf[n] = d;
        n += 1;
    }
    let periods = &mut buf[..n];
    if at <= start || periods.len() < MIN_STAMP_PERIODS {
        return 1;
    }
    periods.sort_unstable();
    let period = periods[periods.len() / 2];
    match step(stamp, at) {
        Some(gap) if period > 0 => ((gap as f64 / period as f64).round() as u32).clamp(1, MAX_GAP),
        _ => 1,
    }
}

/// The stamp of frame `i` less that of frame `i − 1`; `None` when it goes back.
fn step(stamp: &dyn Fn(usize) -> Option<u64>, i: usize) -> Option<u64> {
    stamp(i)?.checked_sub(stamp(i.checked_sub(1)?)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::MapSpec;

    /// A map of one session whose frames are stamped at `stamps`.
    fn stamped(stamps: &[u64]) -> Map {
        let mut m =
            Map::new(MapSpec { model: "m".into(), layer: "l".into(), dim: 2 }).expect("map");
        for (i, &t) in stamps.iter().enumerate() {
            m.append(i as u64, t, &[1.0, 0.0]).expect("append");
        }
        m
    }

    #[test]
    fn a_gap_counts_the_periods_of_the_frames_before_it() {
        // 30 fps with frames 12 and 13 dropped (frame 14 comes three periods after 11), and
        // jitter of a few per cent
        let period = 33_333_333u64;
        let mut stamps: Vec<u64> = (0..12).map(|i| i * period + (i % 3) * 500_000).collect();
        stamps.extend((14..20).map(|i| i * period));
        let m = stamped(&stamps);
        let got: Vec<u32> = (0..stamps.len() as u64).map(|s| m.frames_elapsed(s)).collect();
        // the first 8 differences give no period yet
        assert_eq!(got[..9], [1; 9]);
        assert_eq!(got[9..], [1, 1, 1, 3, 1, 1, 1, 1, 1]);
        let gaps = m.stamp_gaps(0).expect("the map's one session");
        assert_eq!(gaps.missing, 2);
        assert!(gaps.period_ns.is_some_and(|p| p.abs_diff(period) < 1_000_000), "{gaps:?}");
    }

    #[test]
    fn no_period_no_gap_and_a_pause_counts_at_most_max_gap() {
        let period = 10u64;
        let mut stamps: Vec<u64> = (0..10).map(|i| 1_000 + i * period).collect();
        stamps.push(stamps[9] + 1_000 * period); // a pause of the recording
        stamps.push(stamps[10] - 5); // a stamp that goes back
        let m = stamped(&stamps);
        assert_eq!(m.frames_elapsed(10), MAX_GAP);
        assert_eq!(m.frames_elapsed(11), 1);
        assert_eq!(m.frames_elapsed(99), 1, "a frame the map lacks");
        assert!((0..10).all(|s| stamped(&[7; 10]).frames_elapsed(s) == 1), "a period of 0");
        assert_eq!(m.stamp_gaps(0).map(|g| g.missing), Some(u64::from(MAX_GAP) - 1));
        assert_eq!(m.stamp_gaps(1), None);
        assert_eq!(stamp_gaps(&stamps), m.stamp_gaps(0).expect("the whole map"));
        assert_eq!(stamp_gaps(&[]), StampGaps { period_ns: None, missing: 0 });
    }
}
