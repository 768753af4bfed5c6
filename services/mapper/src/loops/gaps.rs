//! The frames elapsed before a stored frame, from the stored frames' timestamps
//! (`mapper.frame_gaps = "stamps"`, docs/algorithms/sequence.md, "Frames known to be dropped"):
//! a frame `k` stamp periods after the frame stored before it in its session comes after `k − 1`
//! dropped ones. Read from the map alone, so a restart's replay gets what the live run got.

use dejavu_index::Map;

/// Stamp differences before the frame, within its session, whose median is its period.
const PERIODS: usize = 32;

/// With fewer differences than this the period is not known yet: the frame counts 1.
const MIN_PERIODS: usize = 8;

/// The most frames one gap counts: a longer one is a pause of the recording rather than a run
/// of drops, and a line moved further than `MAX_GAP · velocity` places has left its evidence.
pub(super) const MAX_GAP: u32 = 16;

/// Frames elapsed before the stored frame `seq`: its stamp's distance from the frame stored
/// before it, in periods (the median of the session's previous [`PERIODS`] differences),
/// rounded and kept to `1..=MAX_GAP`; 1 for a session's first frames, a frame the map lacks, a
/// period of 0 or a stamp that goes back.
pub(super) fn elapsed(map: &Map, seq: u64) -> u32 {
    let Some(at) = map.position(seq) else { return 1 };
    let id = map.session_of(seq).map_or(0, |s| s.id);
    let start = map.session_range(id).map_or(0, |r| r.start);
    let stamp = |i: usize| map.record_at(i).map(|r| r.timestamp_ns);
    let step = |i: usize| stamp(i)?.checked_sub(stamp(i - 1)?);
    let from = at.saturating_sub(PERIODS).max(start + 1);
    let mut periods: Vec<u64> = (from..at).filter_map(step).collect();
    if at <= start || periods.len() < MIN_PERIODS {
        return 1;
    }
    periods.sort_unstable();
    let period = periods[periods.len() / 2];
    match step(at) {
        Some(gap) if period > 0 => ((gap as f64 / period as f64).round() as u32).clamp(1, MAX_GAP),
        _ => 1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dejavu_index::MapSpec;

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
        let got: Vec<u32> = (0..stamps.len() as u64).map(|s| elapsed(&m, s)).collect();
        // the first 8 differences give no period yet
        assert_eq!(got[..9], [1; 9]);
        assert_eq!(got[9..], [1, 1, 1, 3, 1, 1, 1, 1, 1]);
    }

    #[test]
    fn no_period_no_gap_and_a_pause_counts_at_most_max_gap() {
        let period = 10u64;
        let mut stamps: Vec<u64> = (0..10).map(|i| 1_000 + i * period).collect();
        stamps.push(stamps[9] + 1_000 * period); // a pause of the recording
        stamps.push(stamps[10] - 5); // a stamp that goes back
        let m = stamped(&stamps);
        assert_eq!(elapsed(&m, 10), MAX_GAP);
        assert_eq!(elapsed(&m, 11), 1);
        assert_eq!(elapsed(&m, 99), 1, "a frame the map lacks");
        assert!((0..10).all(|s| elapsed(&stamped(&[7; 10]), s) == 1), "a period of 0");
    }
}
