//! The matcher against its brute-force reference, and its behaviour on synthetic traversals
//! whose true matches are known.

use dejavu_sequence::{Lookahead, Params, SeqError, SequenceMatcher, Status, reference};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

mod common;
use common::{dropped, lap_row, on_route, traversal};

fn random_rows(
    rng: &mut ChaCha8Rng,
    frames: usize,
    places: impl Fn(usize) -> usize,
) -> Vec<Vec<f32>> {
    (0..frames).map(|t| (0..places(t)).map(|_| rng.random_range(0.2f32..1.4)).collect()).collect()
}

/// Integer velocities 0..=3, which the brute-force reference sums exactly.
fn small_params() -> Params {
    Params {
        min_null: 2,
        neighbourhood: 2,
        min_velocity: 1.0,
        max_velocity: 3.0,
        velocity_step: 1.0,
        ..Params::default()
    }
}

fn run(params: Params, rows: &[Vec<f32>]) -> Vec<dejavu_sequence::Decision> {
    let mut m = SequenceMatcher::new(params).expect("params");
    rows.iter().map(|r| m.push(r).expect("row")).collect()
}

fn assert_same(fast: &[dejavu_sequence::Decision], slow: &[dejavu_sequence::Decision]) {
    assert_eq!(fast.len(), slow.len());
    for (f, s) in fast.iter().zip(slow) {
        assert_eq!(f.status, s.status, "frame {}", f.frame);
        let (fb, sb) = (f.best.expect("best"), s.best.expect("best"));
        assert_eq!(fb.index, sb.index, "frame {}", f.frame);
        assert_eq!(fb.length, sb.length, "frame {}", f.frame);
        assert!(
            (fb.score - sb.score).abs() < 1e-5,
            "frame {}: {} vs {}",
            f.frame,
            fb.score,
            sb.score
        );
        assert!((fb.velocity - sb.velocity).abs() < 1e-4, "frame {}", f.frame);
        assert!((fb.support_z - sb.support_z).abs() < 1e-4, "frame {}", f.frame);
        assert!((fb.z - sb.z).abs() < 1e-3 * sb.z.abs().max(1.0), "frame {}", f.frame);
    }
}

#[test]
fn equals_the_brute_force_reference_on_random_rows() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for trial in 0..6 {
        let rows = random_rows(&mut rng, 9, |_| 24);
        let params = Params { length: 2 + trial, ..small_params() };
        assert_same(&run(params, &rows), &reference::decisions(&params, &rows));
    }
}

#[test]
fn equals_the_brute_force_reference_on_a_growing_single_run() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for max_velocity in [1.0, 2.0, 3.0] {
        let rows = random_rows(&mut rng, 7, |t| 10 + 3 * t);
        let params = Params { max_velocity, length: 4, ..small_params() };
        assert_same(&run(params, &rows), &reference::decisions(&params, &rows));
    }
}

#[test]
fn equals_the_brute_force_reference_with_segments() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    for (trial, starts) in
        [vec![1], vec![5, 11, 12], vec![3, 9, 17, 23], vec![30]].iter().enumerate()
    {
        let params = Params { length: 3 + trial, ..small_params() };
        for rows in [random_rows(&mut rng, 9, |_| 24), random_rows(&mut rng, 7, |t| 10 + 3 * t)] {
            let mut m = SequenceMatcher::new(params).expect("params");
            m.set_segments(starts);
            let fast: Vec<_> = rows.iter().map(|r| m.push(r).expect("row")).collect();
            assert_same(&fast, &reference::decisions_in_segments(&params, &rows, starts));
        }
    }
}

#[test]
fn equals_the_brute_force_reference_with_frames_elapsed() {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    for trial in 0..4 {
        let rows = random_rows(&mut rng, 9, |t| 20 + 2 * t);
        let elapsed: Vec<u32> = (0..rows.len()).map(|_| rng.random_range(1..=3)).collect();
        let params = Params { length: 3 + trial, ..small_params() };
        let mut m = SequenceMatcher::new(params).expect("params");
        let fast: Vec<_> =
            rows.iter().zip(&elapsed).map(|(r, &e)| m.push_elapsed(r, e).expect("row")).collect();
        assert_same(&fast, &reference::decisions_elapsed(&params, &rows, &elapsed));
    }
}

/// A traversal that runs on from the last places of one segment (a map session) into the
/// first of the next, as if the second session had begun where the first ended: with the
/// segments given, the line there begins at the second segment's first place (no line crosses
/// from one session into the next); without, it runs on from the first segment.
#[test]
fn no_line_crosses_from_one_segment_into_the_next() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let truth = |t: usize| Some(20 + t);
    let rows = traversal(&mut rng, 200, 80, truth);
    let at_45 = |starts: &[usize]| {
        let mut m =
            SequenceMatcher::new(Params { lookahead: 0, ..Params::default() }).expect("params");
        m.set_segments(starts);
        assert_eq!(
            m.segments(),
            &starts.iter().copied().filter(|&s| s > 0).collect::<Vec<_>>()[..]
        );
        let d: Vec<_> = rows.iter().map(|r| m.push(r).expect("row")).collect();
        d[45].best.expect("a best place")
    };
    let (cut, whole) = (at_45(&[60, 0]), at_45(&[]));
    assert!(cut.index.abs_diff(65) <= 1 && whole.index.abs_diff(65) <= 1, "both on the traversal");
    assert!(cut.length <= 7, "a line begun at place 60 (frame 39 on): {} frames", cut.length);
    assert!(whole.length >= 40, "the line from the first segment: {} frames", whole.length);
}

fn correct_accepted(
    decisions: &[dejavu_sequence::Decision],
    truth: impl Fn(usize) -> Option<usize>,
) -> (usize, usize) {
    let (mut right, mut wrong) = (0, 0);
    for d in decisions {
        if let Some(c) = d.accepted() {
            match truth(d.frame as usize) {
                Some(r) if r.abs_diff(c.index) <= 2 => right += 1,
                _ => wrong += 1,
            }
        }
    }
    (right, wrong)
}

#[test]
fn finds_revisits_at_constant_half_and_double_speed_and_reports_the_velocity() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for (speed, num, den) in [("same", 1, 1), ("half", 1, 2), ("double", 2, 1)] {
        let truth = |t: usize| Some(100 + t * num / den);
        let rows = traversal(&mut rng, 500, 120, truth);
        let d = run(Params::default(), &rows);
        let (right, wrong) = correct_accepted(&d, truth);
        assert_eq!(wrong, 0, "{speed} speed: false closures");
        assert!(right >= 100, "{speed} speed: only {right} of 120 frames closed");
        let last = d.last().and_then(|d| d.accepted()).expect("last frame accepted");
        let want = num as f32 / den as f32;
        let v = last.velocity;
        assert!((v - want).abs() < 0.25, "{speed} speed: velocity {v}, expected {want}");
        // the line's length counts the frames of its own velocity (most of the 120)
        assert!(last.length >= 100, "{speed} speed: a line of {} frames", last.length);
    }
}

#[test]
fn a_minimum_line_length_accepts_no_decision_on_a_shorter_line_and_ranks_those_last() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    // a revisit from frame 40 on, after 40 frames of places the reference never saw
    let truth = |t: usize| (t >= 40).then(|| 100 + t - 40);
    let rows = traversal(&mut rng, 500, 120, truth);
    let off = run(Params::default(), &rows);
    // (here the revisit's first closures come on lines of 13 frames)
    let on = run(Params { min_length: 20, ..Params::default() }, &rows);
    let short = |d: &dejavu_sequence::Decision| d.best.is_some_and(|b| b.length < 20);
    assert!(off.iter().any(|d| d.accepted().is_some() && short(d)), "a short line accepted");
    for (a, b) in off.iter().zip(&on) {
        // the lines are the same; only the decision on a short one changes
        let (ab, bb) = (a.best.expect("best"), b.best.expect("best"));
        assert_eq!((ab.index, ab.length, ab.score), (bb.index, bb.length, bb.score));
        if short(b) {
            assert!(b.accepted().is_none(), "frame {} accepted on {} frames", b.frame, bb.length);
            assert!(bb.log_expected_false >= f64::from(20 - bb.length), "frame {}", b.frame);
        } else {
            assert_eq!(a.status, b.status, "frame {}", a.frame);
            assert_eq!(ab.log_expected_false, bb.log_expected_false);
        }
    }
    let (right, wrong) = correct_accepted(&on, truth);
    assert_eq!(wrong, 0);
    assert!(right >= 55, "only {right} of the 80 revisit frames closed");
    // the sparse matcher keeps the same rule
    let mut sparse =
        dejavu_sequence::EitherMatcher::sparse(Params { min_length: 20, ..Params::default() })
            .expect("params");
    let mut closed = 0;
    for row in &rows {
        let d = sparse.step_row(row, true, 1).expect("row");
        if let Some(c) = d.accepted() {
            assert!(c.length >= 20, "frame {} accepted on {} frames", d.frame, c.length);
            closed += 1;
        }
    }
    assert!(closed >= 40, "the sparse matcher closes {closed}");
}

#[test]
fn stops_and_dropped_frames_keep_the_sequence() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    // The query stands still for 15 frames at reference 160, then goes on; then drops frames.
    let truth = |t: usize| {
        Some(match t {
            0..60 => 100 + t,
            60..75 => 160,
            75..100 => 160 + (t - 75),
            _ => 185 + 2 * (t - 100),
        })
    };
    let rows = traversal(&mut rng, 500, 130, truth);
    let (right, wrong) = correct_accepted(&run(Params::default(), &rows), truth);
    assert_eq!(wrong, 0);
    // The stop is followed at velocity 0.5 (no stop line by default): a few frames there and
    // at the change to double speed go undecided, none goes wrong; the revisit's first
    // `min_length` (10) frames are not accepted.
    assert!(right >= 90, "only {right} of 130 frames closed");
}

#[test]
fn frames_known_to_be_dropped_move_the_lines_across_the_gap() {
    let mut rng = ChaCha8Rng::seed_from_u64(19);
    let (elapsed, place) = dropped(&mut rng, 100, 120);
    let truth = |t: usize| Some(place[t]);
    let rows = traversal(&mut rng, 400, 120, truth);
    let params = Params { lookahead: 0, ..Params::default() };
    let mut told = SequenceMatcher::new(params).expect("params");
    let known: Vec<_> =
        rows.iter().zip(&elapsed).map(|(r, &e)| told.push_elapsed(r, e).expect("row")).collect();
    let (right, wrong) = correct_accepted(&known, truth);
    let (unknown_right, unknown_wrong) = correct_accepted(&run(params, &rows), truth);
    // Told the gaps, the lines of velocity 1 stay on the traversal and report velocity 1;
    // counting every frame as one, the drops are an uneven speed no one line follows, and the
    // line's end runs off the true place.
    eprintln!("told: {right} right, {wrong} wrong; not told: {unknown_right}, {unknown_wrong}");
    assert_eq!(wrong, 0);
    assert!(right >= 100 && right > unknown_right, "{right} (told) vs {unknown_right} of 120");
    let v = known[110].best.expect("a best place").velocity;
    assert!((v - 1.0).abs() < 0.2, "velocity {v}");
    // The look-ahead traces a frame back by the frames elapsed, not the frames received.
    let ahead = Params::default();
    let mut m = SequenceMatcher::new(ahead).expect("params");
    let mut la = Lookahead::new(&ahead);
    let (mut out, mut dist) = (Vec::new(), |&t: &usize, j: usize| rows[t][j]);
    for (t, (r, &e)) in rows.iter().zip(&elapsed).enumerate() {
        la.record_elapsed(
            t,
            m.push_elapsed(r, e).expect("row"),
            r.len(),
            (true, e),
            &mut dist,
            &mut out,
        );
    }
    la.flush(&mut dist, &mut out);
    let decided: Vec<_> = out.into_iter().map(|(_, d)| d).collect();
    let (ahead_right, ahead_wrong) = correct_accepted(&decided, truth);
    eprintln!("with the look-ahead: {ahead_right} right, {ahead_wrong} wrong");
    assert_eq!(ahead_wrong, 0);
    assert!(ahead_right >= right, "{ahead_right} with the look-ahead, {right} without");
}

#[test]
fn repeated_frames_take_the_moving_frames_decision_and_move_no_line() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let truth = |t: usize| Some(100 + t);
    let rows = traversal(&mut rng, 500, 80, truth);
    let plain = run(Params::default(), &rows);
    // After 10 moving frames, every frame twice, then a stop of 15 repeats of frame 50: the
    // camera repeated its rows.
    let mut order: Vec<usize> = (0..10).collect();
    order.extend((10..40).flat_map(|t| [t, t]));
    order.extend(40..=50);
    order.extend(std::iter::repeat_n(50, 15));
    order.extend(51..80);
    let repeated: Vec<Vec<f32>> = order.iter().map(|&t| rows[t].clone()).collect();
    let held = run(Params::default(), &repeated);
    let mut seen = std::collections::HashSet::new();
    for (d, &t) in held.iter().zip(&order) {
        let first = seen.insert(t);
        assert_eq!(d.stationary, !first, "frame {} (original {t})", d.frame);
        let p = &plain[t];
        assert_eq!(d.status, p.status, "frame {} (original {t})", d.frame);
        assert_eq!(d.best.map(|c| c.index), p.best.map(|c| c.index), "original {t}");
    }
    // Off, the repeats drag the lines: decisions differ from the plain run's.
    let off = run(Params { stationary_ratio: 0.0, ..Params::default() }, &repeated);
    assert!(off.iter().all(|d| !d.stationary));
    let moved = off
        .iter()
        .zip(&order)
        .filter(|(d, t)| d.best.map(|c| c.index) != plain[**t].best.map(|c| c.index));
    assert!(moved.count() > 5, "repeats without the test should move the lines");
}

#[test]
fn a_traversal_of_new_places_gives_no_closure_and_a_loop_end_stops_them() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    // 60 frames of revisit, then 200 frames of places the reference never saw.
    let truth = |t: usize| (t < 60).then_some(200 + t);
    let rows = traversal(&mut rng, 600, 260, truth);
    let d = run(Params::default(), &rows);
    let (right, wrong) = correct_accepted(&d, truth);
    // (the revisit's first `min_length`, 10, frames are not accepted)
    assert!(right >= 45, "only {right} of 60 revisit frames closed");
    // The recent-support horizon (3 frames) may carry a closure or two past the loop's end,
    // never more, and none later than 5 frames after it.
    assert!(wrong <= 3, "{wrong} closures after the loop ended");
    let statuses: Vec<Status> = d[65..].iter().map(|d| d.status).collect();
    assert!(statuses.iter().all(|s| *s != Status::Accepted));
    assert!(
        statuses.contains(&Status::NoSequenceSupport) || statuses.contains(&Status::LowConfidence)
    );
}

#[test]
fn confidence_is_calibrated_on_rows_without_any_match() {
    // Rows of pure chance: the confidence exp(-E) of the best should rarely pass 0.99.
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let rows = traversal(&mut rng, 1000, 600, |_| None);
    let d = run(Params::default(), &rows);
    let alarms = d.iter().filter(|d| d.best.is_some_and(|c| c.confidence >= 0.99)).count();
    assert!(alarms <= 6, "{alarms} of 600 chance frames at confidence >= 0.99");
}

#[test]
fn bad_rows_and_settings_are_refused_naming_what_is_wrong() {
    let mut m = SequenceMatcher::new(Params::default()).expect("params");
    let err = m.push(&[0.5, f32::NAN, 0.7]).expect_err("NaN");
    assert!(matches!(err, SeqError::BadDistance { frame: 0, place: 1, .. }), "{err}");
    assert!(err.to_string().contains("place 1"), "{err}");
    assert!(m.push(&[0.5, -1.0]).is_err());
    let err = m.push_elapsed(&[0.5, 0.7], 0).expect_err("no time elapsed");
    assert!(matches!(err, SeqError::NoTimeElapsed { frame: 0 }), "{err}");
    assert!(err.to_string().contains("0 frames elapsed"), "{err}");
    for (p, key) in [
        (Params { length: 0, ..Params::default() }, "length"),
        (Params { min_velocity: 0.0, ..Params::default() }, "min_velocity"),
        (Params { max_velocity: 0.2, ..Params::default() }, "max_velocity"),
        (Params { velocity_step: 0.0, ..Params::default() }, "velocity_step"),
        (Params { min_confidence: 1.5, ..Params::default() }, "min_confidence"),
        (Params { min_support_z: f64::NAN, ..Params::default() }, "min_support_z"),
        (Params { support_length: 0, ..Params::default() }, "support_length"),
        (Params { min_null: 1, ..Params::default() }, "min_null"),
        (Params { stationary_ratio: 1.0, ..Params::default() }, "stationary_ratio"),
        (Params { stationary_ratio: f64::NAN, ..Params::default() }, "stationary_ratio"),
        (Params { lookahead: 10_001, ..Params::default() }, "lookahead"),
        (Params { min_length: 10_001, ..Params::default() }, "min_length"),
    ] {
        let e = SequenceMatcher::new(p).expect_err(key);
        assert!(e.to_string().contains(key), "{e}");
    }
}

#[test]
fn an_empty_row_has_no_candidate() {
    let mut m = SequenceMatcher::new(Params::default()).expect("params");
    let d = m.push(&[]).expect("empty row");
    assert_eq!(d.status, Status::TooFewCandidates);
    assert!(d.best.is_none());
}

/// A single run that drives the same route of `route` places `laps` times: frame `t` is at
/// route position `t % route`, the map holds every frame up to `t - exclude`, and each of them
/// at the same position (earlier laps) is a true match. Returns accepted frames per lap and the
/// wrong ones, the matcher told of each accepted closure as it is made (`link`).
fn laps(route: usize, laps: usize, exclude: usize, link: bool) -> (Vec<usize>, usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut m = SequenceMatcher::new(Params::default()).expect("params");
    let (mut per_lap, mut wrong) = (vec![0; laps], 0);
    for t in 0..route * laps {
        let row = lap_row(&mut rng, route, t, t.saturating_sub(exclude));
        let d = m.push(&row).expect("row");
        if let Some(c) = d.accepted() {
            if on_route(route, c.index, t, 2) {
                per_lap[t / route] += 1;
                if link {
                    m.link(t, c.index);
                }
            } else {
                wrong += 1;
            }
        }
    }
    (per_lap, wrong)
}

#[test]
fn every_lap_of_a_repeated_route_closes_once_the_matcher_knows_its_closures() {
    let (linked, wrong_linked) = laps(150, 6, 30, true);
    let (unlinked, wrong_unlinked) = laps(150, 6, 30, false);
    for (lap, &n) in linked.iter().enumerate().skip(1) {
        assert!(n >= 120, "lap {lap}: only {n} of 150 frames closed: {linked:?}");
    }
    assert!(
        wrong_linked <= wrong_unlinked,
        "links add false closures: {wrong_linked} against {wrong_unlinked}"
    );
    // Without the links the earlier laps are chance places as good as the best: the closures
    // fade lap by lap (what this test guards against).
    assert!(unlinked[4] + unlinked[5] < 60, "unlinked laps 4 and 5: {unlinked:?}");
}

#[test]
fn a_peek_decides_as_a_push_would_and_leaves_the_state_as_it_was() {
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    // A single run that grows by one place a frame and stands still for a while (so peeks meet
    // stationary rows too), each stored frame preceded by a frame that is only looked at: a
    // repeat of the last row, a near repeat, or an unrelated row.
    let truth = |t: usize| Some(if (40..55).contains(&t) { 140 } else { 100 + t.min(40) });
    let rows = traversal(&mut rng, 400, 90, truth);
    let grown = |t: usize| rows[t][..300 + t].to_vec();
    let mut looked = SequenceMatcher::new(Params::default()).expect("params");
    let mut plain = SequenceMatcher::new(Params::default()).expect("params");
    let mut stationary_peeks = 0;
    for t in 0..rows.len() {
        let other: Vec<f32> = match t % 3 {
            0 if t > 0 => grown(t - 1),
            1 => grown(t).iter().map(|d| d + 0.001).collect(),
            _ => (0..300 + t).map(|_| rng.random_range(0.2f32..1.4)).collect(),
        };
        let expected = looked.clone().push(&other).expect("row");
        let peeked = looked.peek(&other).expect("row");
        assert_eq!(peeked, expected, "frame {t}: a peek differs from a push on a copy");
        stationary_peeks += usize::from(peeked.stationary);
        let (a, b) = (looked.push(&grown(t)).expect("row"), plain.push(&grown(t)).expect("row"));
        assert_eq!(a, b, "frame {t}: a peek before it changed the decision");
        assert_eq!(looked.scores(), plain.scores(), "frame {t}: a peek changed the scores");
        assert_eq!(looked.frames(), plain.frames());
    }
    assert!(stationary_peeks > 0, "no peek met a stationary row");
    // A shorter row (places removed) is looked at on a copy, and changes nothing either.
    let short = grown(10);
    assert_eq!(looked.peek(&short).expect("row"), looked.clone().push(&short).expect("row"));
    let next = grown(rows.len() - 1);
    assert_eq!(looked.push(&next).expect("row"), plain.push(&next).expect("row"));
}

/// [`run`] with `params.lookahead`: each frame's decision as [`Lookahead`] makes it.
fn run_lookahead(params: Params, rows: &[Vec<f32>]) -> Vec<dejavu_sequence::Decision> {
    let mut m = SequenceMatcher::new(params).expect("params");
    let mut la = Lookahead::new(&params);
    let (mut out, mut dist) = (Vec::new(), |&t: &usize, j: usize| rows[t][j]);
    for (t, r) in rows.iter().enumerate() {
        la.record(t, m.push(r).expect("row"), r.len(), true, &mut dist, &mut out);
    }
    la.flush(&mut dist, &mut out);
    assert!(out.iter().enumerate().all(|(t, (tok, d))| *tok == t && d.frame == t as u64));
    out.into_iter().map(|(_, d)| d).collect()
}

#[test]
fn a_lookahead_places_the_frames_after_a_change_of_speed_where_the_causal_line_lags() {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    // same speed for 60 frames, then double speed
    let truth = |t: usize| Some(if t < 60 { 100 + t } else { 160 + 2 * (t - 60) });
    let rows = traversal(&mut rng, 500, 120, truth);
    let exact = |d: &[dejavu_sequence::Decision]| {
        let on = |d: &&dejavu_sequence::Decision| {
            d.accepted().is_some_and(|c| truth(d.frame as usize).unwrap().abs_diff(c.index) <= 1)
        };
        d[60..90].iter().filter(on).count()
    };
    let causal = run(Params::default(), &rows);
    let ahead = run_lookahead(Params::default(), &rows);
    assert_eq!(Params::default().lookahead, 10);
    let (right, wrong) = correct_accepted(&ahead, truth);
    assert_eq!(wrong, 0, "false closures with the look-ahead");
    assert!(right >= 100, "only {right} of 120 frames closed with the look-ahead");
    let (c, a) = (exact(&causal), exact(&ahead));
    eprintln!("frames 60-89 placed within one place: causal {c}, look-ahead {a}");
    assert!(a > c, "look-ahead {a} frames within one place, causal {c}");
    let none = Params { lookahead: 0, ..Params::default() };
    assert_eq!(run_lookahead(none, &rows), causal, "lookahead 0 is causal");
}
