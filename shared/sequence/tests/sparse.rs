//! The sparse matcher against the dense one on synthetic traversals whose true matches are
//! known, at maps beyond its windows' tiling (20 000 places), and its per-frame work against
//! the map's size.

use std::collections::BTreeSet;

use dejavu_sequence::{
    Decision, Params, SPARSE_CANDIDATES, SeqError, SequenceMatcher, SparseError, SparseMatcher,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

mod common;
use common::{dropped, lap_row, on_route, traversal};

/// The `k` nearest places of a row, as the index gives them (here: exactly).
fn top_k(row: &[f32], k: usize) -> Vec<(usize, f32)> {
    let mut all: Vec<(usize, f32)> = row.iter().copied().enumerate().collect();
    if all.len() > k {
        all.select_nth_unstable_by(k, |a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        all.truncate(k);
    }
    all
}

fn dense(rows: &[Vec<f32>]) -> Vec<Decision> {
    let mut m = SequenceMatcher::new(Params::default()).expect("params");
    rows.iter().map(|r| m.push(r).expect("row")).collect()
}

fn sparse(rows: &[Vec<f32>]) -> Vec<Decision> {
    let mut m = SparseMatcher::new(Params::default()).expect("params");
    rows.iter()
        .map(|r| m.push(r.len(), &top_k(r, SPARSE_CANDIDATES), |j| r[j]).expect("row"))
        .collect()
}

/// Frames accepted with the true place (within 2) and frames accepted wrongly.
fn accepted(
    decisions: &[Decision],
    truth: &dyn Fn(usize) -> Option<usize>,
) -> (BTreeSet<u64>, BTreeSet<u64>) {
    let (mut right, mut wrong) = (BTreeSet::new(), BTreeSet::new());
    for d in decisions {
        if let Some(c) = d.accepted() {
            match truth(d.frame as usize) {
                Some(r) if r.abs_diff(c.index) <= 2 => right.insert(d.frame),
                _ => wrong.insert(d.frame),
            };
        }
    }
    (right, wrong)
}

type Truth = Box<dyn Fn(usize) -> Option<usize>>;

#[test]
fn accepts_the_dense_matchers_true_closures_at_20000_places() {
    const PLACES: usize = 20_000;
    let scenarios: Vec<(&str, usize, Truth)> = vec![
        ("same speed", 120, Box::new(|t: usize| Some(9_000 + t))),
        ("half speed", 120, Box::new(|t: usize| Some(9_000 + t / 2))),
        ("double speed", 120, Box::new(|t: usize| Some(9_000 + 2 * t))),
        (
            "stop and drops",
            130,
            Box::new(|t: usize| {
                Some(match t {
                    0..60 => 13_100 + t,
                    60..75 => 13_160,
                    75..100 => 13_160 + (t - 75),
                    _ => 13_185 + 2 * (t - 100),
                })
            }),
        ),
        ("loop end", 260, Box::new(|t: usize| (t < 60).then_some(5_200 + t))),
        ("no match", 300, Box::new(|_: usize| None)),
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let (mut dense_right, mut both, mut extra_wrong) = (0, 0, 0);
    for (name, frames, truth) in &scenarios {
        let rows = traversal(&mut rng, PLACES, *frames, truth);
        let (dr, dw) = accepted(&dense(&rows), &**truth);
        let (sr, sw) = accepted(&sparse(&rows), &**truth);
        let common = dr.intersection(&sr).count();
        let extra: Vec<_> = sw.difference(&dw).collect();
        eprintln!(
            "{name}: dense accepts {} right, {} wrong; sparse {} right ({common} of the \
             dense's), {} wrong ({} the dense does not make)",
            dr.len(),
            dw.len(),
            sr.len(),
            sw.len(),
            extra.len()
        );
        assert!(
            common as f64 >= 0.9 * dr.len() as f64,
            "{name}: sparse closes {common} of the dense's {} closures",
            dr.len()
        );
        dense_right += dr.len();
        both += common;
        extra_wrong += extra.len();
    }
    eprintln!("all: {both} of the dense's {dense_right} true closures, {extra_wrong} extra false");
    assert!(dense_right >= 400, "the dense matcher closes only {dense_right}");
    assert!(both as f64 >= 0.95 * dense_right as f64, "{both} of {dense_right}");
    assert_eq!(extra_wrong, 0, "false closures the dense matcher does not make");
}

/// A deterministic pseudo-random number in [0, 1) of (frame, place): rows of any size without
/// storing them.
fn noise(t: usize, j: usize) -> f32 {
    let mut z = (((t as u64) << 32) ^ j as u64).wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
}

/// The distance of frame `t` to place `j` of a traversal with `truth`, as `traversal` draws it.
fn hashed(t: usize, j: usize, truth: Option<usize>) -> f32 {
    let base = if truth.is_some_and(|r| r.abs_diff(j) <= 1) { 0.75 } else { 0.9 };
    base + 0.3 * noise(t, j)
}

/// The sparse matcher over `places` places and `frames` frames of `truth`, the candidates the
/// exact top 32 of each row: the most re-scorings of a frame, and the frames closed correctly
/// and wrongly.
fn run_hashed(
    places: usize,
    frames: usize,
    truth: impl Fn(usize) -> Option<usize>,
) -> (usize, usize, usize) {
    let mut m = SparseMatcher::new(Params::default()).expect("params");
    let (mut most, mut right, mut wrong) = (0, 0, 0);
    for t in 0..frames {
        let tr = truth(t);
        let mut best: Vec<(usize, f32)> = Vec::with_capacity(SPARSE_CANDIDATES + 1);
        for j in 0..places {
            let d = hashed(t, j, tr);
            if best.len() < SPARSE_CANDIDATES || d < best[best.len() - 1].1 {
                let at = best.partition_point(|c| c.1 <= d);
                best.insert(at, (j, d));
                best.truncate(SPARSE_CANDIDATES);
            }
        }
        let d = m.push(places, &best, |j| hashed(t, j, tr)).expect("frame");
        most = most.max(m.rescored());
        if let Some(c) = d.accepted() {
            match tr {
                Some(r) if r.abs_diff(c.index) <= 2 => right += 1,
                _ => wrong += 1,
            }
        }
    }
    (most, right, wrong)
}

/// As the dense matcher's `no_line_crosses_from_one_segment_into_the_next`: at 3 000 places
/// (the windows at random places of their strata), a traversal runs on from the last places
/// of one segment into the first of the next; with the segments given its line begins again
/// at the seam (a line that young needs frames to stand out among 3 000 places: checked 35
/// frames on).
#[test]
fn frames_known_to_be_dropped_move_the_hypotheses_across_the_gap() {
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let (elapsed, place) = dropped(&mut rng, 12_000, 120);
    let truth = move |t: usize| Some(place[t]);
    let rows = traversal(&mut rng, 20_000, 120, &truth);
    let mut m = SparseMatcher::new(Params { lookahead: 0, ..Params::default() }).expect("params");
    let decisions: Vec<Decision> = rows
        .iter()
        .zip(&elapsed)
        .map(|(r, &e)| {
            m.push_elapsed((r.len(), e), &top_k(r, SPARSE_CANDIDATES), |j| r[j]).expect("row")
        })
        .collect();
    let (right, wrong) = accepted(&decisions, &truth);
    assert!(wrong.is_empty(), "false closures at frames {wrong:?}");
    assert!(right.len() >= 100, "only {} of 120 frames closed", right.len());
    let zero = m.push_elapsed((3, 0), &[], |_| 0.5);
    assert!(matches!(zero, Err(SparseError::Seq(SeqError::NoTimeElapsed { .. }))), "{zero:?}");
}

#[test]
fn no_line_crosses_from_one_segment_into_the_next() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let truth = |t: usize| Some(2_440 + t);
    let rows = traversal(&mut rng, 3_000, 80, truth);
    let at_75 = |starts: &[usize]| {
        let mut m =
            SparseMatcher::new(Params { lookahead: 0, ..Params::default() }).expect("params");
        m.set_segments(starts);
        assert_eq!(m.segments(), starts);
        let d: Vec<Decision> = rows
            .iter()
            .map(|r| m.push(r.len(), &top_k(r, SPARSE_CANDIDATES), |j| r[j]).expect("row"))
            .collect();
        d[75].best.expect("a best place")
    };
    let (cut, whole) = (at_75(&[2_480]), at_75(&[]));
    let on = |c: &dejavu_sequence::Candidate| c.index.abs_diff(2_515) <= 1;
    assert!(on(&cut) && on(&whole), "both on the traversal: {cut:?} {whole:?}");
    assert!(cut.length <= 37, "a line begun at place 2 480 (frame 39 on): {} frames", cut.length);
    assert!(whole.length >= 70, "the line from the first segment: {} frames", whole.length);
}

#[test]
fn per_frame_rescoring_is_bounded_by_a_constant_not_the_map() {
    let bound = SparseMatcher::max_rescorings();
    let mut seen = Vec::new();
    for places in [1_000, 100_000] {
        // 60 frames of a revisit, then 20 of places never seen.
        let (most, right, wrong) = run_hashed(places, 80, |t| (t < 60).then_some(300 + t));
        eprintln!("{places} places: at most {most} re-scorings a frame (bound {bound})");
        assert!(most <= bound, "{places} places: {most} re-scorings in a frame");
        // the revisit is found at either size (the dense matcher's loop-end test: >= 50 of 60
        // at 600 places; a larger map needs a more distinctive best)
        assert!(right >= 40 && wrong <= 3, "{places} places: {right} right, {wrong} wrong");
        seen.push(most);
    }
    // The bound is a constant: a tenth of the larger map, and the larger map's frames need no
    // more than the bound whatever their count.
    assert!(bound * 10 <= 100_000, "bound {bound}");
    assert!(seen[1] <= bound && seen[0] <= seen[1], "{seen:?}");
}

#[test]
fn confidence_is_calibrated_on_rows_without_any_match_at_20000_places() {
    let (_, _, alarms) = run_hashed(20_000, 400, |_| None);
    eprintln!("{alarms} of 400 chance frames accepted");
    assert!(alarms <= 4, "{alarms} of 400 chance frames accepted");
}

/// The repeated route of tests/matcher.rs (`laps`), through the sparse matcher.
#[test]
fn every_lap_of_a_repeated_route_closes_once_the_sparse_matcher_knows_its_closures() {
    let (route, laps, exclude) = (150, 6, 30);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut m = SparseMatcher::new(Params::default()).expect("params");
    let (mut per_lap, mut wrong) = (vec![0; laps], 0);
    for t in 0..route * laps {
        let places = t.saturating_sub(exclude);
        let row = lap_row(&mut rng, route, t, places);
        let d = m.push(places, &top_k(&row, SPARSE_CANDIDATES), |j| row[j]).expect("row");
        if let Some(c) = d.accepted() {
            if on_route(route, c.index, t, 2) {
                per_lap[t / route] += 1;
                m.link(t, c.index);
            } else {
                wrong += 1;
            }
        }
    }
    eprintln!("closed per lap {per_lap:?}, {wrong} false closures");
    for (lap, &n) in per_lap.iter().enumerate().skip(1) {
        assert!(n >= 120, "lap {lap}: only {n} of 150 frames closed: {per_lap:?}");
    }
    assert!(wrong <= 3, "{wrong} false closures");
}

#[test]
fn bad_candidates_and_distances_are_refused_naming_them() {
    let mut m = SparseMatcher::new(Params::default()).expect("params");
    let row = [0.5f32; 40];
    let e = m.push(40, &[(3, 0.5), (40, 0.5)], |j| row[j]).expect_err("out of range");
    assert!(matches!(e, SparseError::CandidateOutOfRange { place: 40, places: 40, .. }), "{e}");
    assert!(e.to_string().contains("place 40"), "{e}");
    let e = m.push(40, &[(3, f32::NAN)], |j| row[j]).expect_err("NaN candidate");
    assert!(e.to_string().contains("place 3"), "{e}");
    let e = m.push(40, &[(3, 0.5)], |j| if j == 7 { -1.0 } else { row[j] }).expect_err("negative");
    assert!(
        matches!(e, SparseError::Seq(SeqError::BadDistance { place: 7, .. })),
        "the callback's bad distance names its place: {e}"
    );
    let bad = Params { min_null: 1, ..Params::default() };
    let e = SparseMatcher::new(bad).expect_err("min_null");
    assert!(e.to_string().contains("min_null"), "{e}");
    // An empty row and no candidates: no candidate, no panic.
    let d = m.push(0, &[], |_| 0.0).expect("empty row");
    assert!(d.best.is_none());
}
