//! The rule against the offline matcher: batches, duplicates, sessions, restarts, links.

use super::*;
use dejavu_index::MapSpec;
use dejavu_protocol::{NO_SEQ, NO_SESSION, decision, matcher};
use dejavu_sequence::SequenceMatcher;

fn cfg(matcher: &str) -> MapperConfig {
    let text = format!(
        "[source]\nfolders = [\"f\"]\n[model]\nlayers = [\"l\"]\n[mapper]\nlayer = \"l\"\n\
             map_file = \"m\"\nexclude_window = 5\nmatcher = \"{matcher}\"\nthreshold = 0.5\n"
    );
    let mut mapper =
        dejavu_config::Config::parse(&text, std::path::Path::new("a.toml")).expect("config").mapper;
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
    let mut m = Map::new(MapSpec { model: "m".into(), layer: "l".into(), dim: 32 }).expect("map");
    let mut x = 1u64;
    let mut noise = || {
        x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((x >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    };
    let route: Vec<Vec<f32>> = (0..places).map(|_| (0..32).map(|_| noise()).collect()).collect();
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
    assert_eq!(all(&mut restarted, &map, &(100..120).collect::<Vec<_>>()), want[100..].to_vec());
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
    assert!(after * 10 >= dense_after * 9, "auto closes {after}, the dense matcher {dense_after}");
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
            d.iter().enumerate().map(|(i, v)| v + 1e-3 * ((i as u64 * 7 + k) % 5) as f32).collect()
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
    let want = if nearest.distance <= 0.5 { decision::ACCEPTED } else { decision::ABOVE_THRESHOLD };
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

/// Offline: the matcher over the map's rows (exclusion window 5), told `elapsed[i]` frames before
/// frame i, each decision through the look-ahead, an accepted closure linking its places when
/// it is made (as `dejavu eval` does).
fn offline(map: &Map, params: dejavu_sequence::Params, elapsed: &[u32]) -> Vec<LoopClosure> {
    let seqs: Vec<u64> = (0..map.len() as u64).collect();
    let rows = map.distance_rows(&seqs, 5).expect("rows");
    let mut m = SequenceMatcher::new(params).expect("matcher");
    let mut la = Lookahead::new(&params);
    let mut dist = |&i: &usize, j: usize| rows[i][j];
    let (mut done, mut want) = (Vec::new(), Vec::new());
    for (i, row) in rows.iter().enumerate() {
        let d = m.push_elapsed(row, elapsed[i]).expect("push");
        la.record_elapsed(i, d, row.len(), (true, elapsed[i]), &mut dist, &mut done);
        for (i, d) in done.drain(..) {
            if let Some(c) = d.accepted() {
                m.link(i, c.index);
            }
            want.push(sequence(map, i as u64, &d));
        }
    }
    la.flush(&mut dist, &mut done);
    want.extend(done.iter().map(|(i, d)| sequence(map, *i as u64, d)));
    want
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
    let want = offline(&map, ahead(10).sequence, &vec![1; seqs.len()]);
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

/// Stamp period of [`dropped_lap`]'s frames (30 fps).
const PERIOD: u64 = 33_333_333;

/// A route of 100 places driven twice in one session at 30 fps, the second lap with about a
/// fifth of its frames dropped at random (runs of one to three): each stored frame's stamp is
/// that of the frame the camera took. Returns the map and each stored frame's route place.
fn dropped_lap() -> (Map, Vec<u64>) {
    let route = drive(1, 100);
    let mut m = Map::new(route.spec().clone()).expect("map");
    let mut x = 7u64;
    let mut shown = Vec::new();
    for t in 0..200u64 {
        x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        if t >= 100 && (x >> 33).is_multiple_of(5) && !t.is_multiple_of(100) {
            continue; // dropped: the camera took it, the pipeline never got it
        }
        let place = route.record_at((t % 100) as usize).expect("place");
        let mut d: Vec<f32> = place.descriptor.to_vec();
        if t >= 100 {
            // the second lap sees the place again, not the same image
            let y = x.rotate_left(17);
            d.iter_mut()
                .enumerate()
                .for_each(|(i, v)| *v += 0.05 * (((y >> (i % 60)) & 1) as f32 - 0.5));
            let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
            d.iter_mut().for_each(|v| *v /= n);
        }
        m.append(shown.len() as u64, 1_000 + t * PERIOD, &d).expect("append");
        shown.push(t % 100);
    }
    (m, shown)
}

#[test]
fn frame_gaps_from_the_stamps_feed_the_matcher_as_the_offline_one_is_told_them() {
    let (map, place) = dropped_lap();
    let seqs: Vec<u64> = (0..map.len() as u64).collect();
    // the frames elapsed as the camera took them (none more than 3 in a row dropped)
    let stamp = |s: u64| map.get(s).expect("frame").timestamp_ns;
    let elapsed: Vec<u32> = seqs
        .iter()
        .map(|&s| if s == 0 { 1 } else { ((stamp(s) - stamp(s - 1)) / PERIOD) as u32 })
        .collect();
    assert!(elapsed.iter().any(|&e| e > 1) && elapsed.iter().all(|&e| e <= 4));
    let text = "[source]\nfolders = [\"f\"]\n[model]\nlayers = [\"l\"]\n[mapper]\nlayer = \"l\"\n\
                map_file = \"m\"\nexclude_window = 5\nkeyframes = \"off\"\nframe_gaps = \"stamps\"\n";
    let stamped =
        dejavu_config::Config::parse(text, std::path::Path::new("a.toml")).expect("config").mapper;
    for lookahead in [0, 10] {
        let mut c = stamped.clone();
        c.sequence.lookahead = lookahead;
        let want = offline(&map, c.sequence, &elapsed);
        // the mapper, in batches of 4, its gaps from the map's stamps
        let mut rule = Rule::new(&c, 512).expect("rule");
        let mut got: Vec<LoopClosure> =
            seqs.chunks(4).flat_map(|b| all(&mut rule, &map, b)).collect();
        got.extend(rule.flush(&map));
        assert_eq!(got, want, "lookahead {lookahead}: the offline matcher's decisions");
        // the second lap's closures each on its place, more of them than without the gaps
        let right = |c: &[LoopClosure]| {
            let ok = |c: &LoopClosure| place[c.query_seq as usize].abs_diff(c.match_seq) <= 2;
            let accepted: Vec<&LoopClosure> =
                c.iter().filter(|c| c.query_seq >= 100 && c.is_accepted()).collect();
            (accepted.iter().filter(|c| ok(c)).count(), accepted.len())
        };
        let mut plain = c.clone();
        plain.frame_gaps = FrameGaps::Off;
        let mut rule = Rule::new(&plain, 512).expect("rule");
        let mut without: Vec<LoopClosure> =
            seqs.chunks(4).flat_map(|b| all(&mut rule, &map, b)).collect();
        without.extend(rule.flush(&map));
        let ((with_right, with_all), (plain_right, plain_all)) = (right(&got), right(&without));
        assert_eq!(with_right, with_all, "lookahead {lookahead}: a closure off its place");
        eprintln!("lookahead {lookahead}: {with_right} told, {plain_right} of {plain_all} not");
        assert!(
            with_right > plain_right,
            "lookahead {lookahead}: {with_right} closed told the gaps, {plain_right} of {plain_all} not"
        );
    }
    // a restart replaying the map's first frames gives the later frames the same decisions
    let mut c0 = stamped.clone();
    c0.sequence.lookahead = 0;
    let mut one_run = Rule::new(&c0, 512).expect("rule");
    let want: Vec<LoopClosure> = seqs.chunks(4).flat_map(|b| all(&mut one_run, &map, b)).collect();
    let k = 150;
    let mut restarted = Rule::new(&c0, 512).expect("rule");
    restarted.restore(&prefix(&map, k, &[]), 5, 1_000).expect("restore");
    let later: Vec<u64> = (k as u64..map.len() as u64).collect();
    let got: Vec<LoopClosure> =
        later.chunks(4).flat_map(|b| all(&mut restarted, &map, b)).collect();
    assert_eq!(got, want[k..].to_vec(), "the replay's gaps are the live run's");
}
