//! In-memory map: the loop-closure rule against the batch search, queries, validation.

use dejavu_index::{Map, MapError, MapSpec, MatRef, knn, knn_single_run};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn normalised(rows: usize, dim: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v: Vec<f32> = (0..rows * dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    for r in v.chunks_exact_mut(dim) {
        let n = r.iter().map(|x| x * x).sum::<f32>().sqrt();
        r.iter_mut().for_each(|x| *x /= n);
    }
    v
}

fn map_of(data: &[f32], dim: usize) -> Map {
    let mut m = Map::new(MapSpec { model: "m".into(), layer: "l".into(), dim }).expect("map");
    for (s, d) in data.chunks_exact(dim).enumerate() {
        m.append(s as u64, 7 * s as u64, d).expect("append");
    }
    m
}

#[test]
fn incremental_detect_loop_equals_batch_single_run() {
    let (n, dim, w) = (400, 48, 25);
    let data = normalised(n, dim, 11);
    let batch = knn_single_run(MatRef::new(&data, n, dim).expect("mat"), 1, w).expect("knn");
    // Grow the map one frame at a time, as the mapper does, and test each new frame.
    let mut m = Map::new(MapSpec { model: "m".into(), layer: "l".into(), dim }).expect("map");
    for (s, d) in data.chunks_exact(dim).enumerate() {
        m.append(s as u64, 0, d).expect("append");
        let online = m.nearest_older(s as u64, w as u64).expect("search");
        match (online, batch[s].first()) {
            (None, None) => {}
            (Some(a), Some(b)) => {
                assert_eq!(a.seq, b.index as u64, "frame {s}");
                assert!(
                    (a.distance - b.distance).abs() <= 1e-6,
                    "frame {s}: {} vs {}",
                    a.distance,
                    b.distance
                );
            }
            (a, b) => panic!("frame {s}: online {a:?} vs batch {b:?}"),
        }
        // Threshold acceptance: accepted exactly when distance <= threshold.
        if let Some(b) = batch[s].first() {
            assert_eq!(
                m.detect_loop(s as u64, w as u64, b.distance).expect("detect").map(|x| x.seq),
                Some(b.index as u64)
            );
            assert_eq!(m.detect_loop(s as u64, w as u64, b.distance - 1e-4).expect("detect"), None);
        }
    }
    assert!(batch.iter().skip(w + 1).all(|l| l.len() == 1));
}

#[test]
fn batched_loop_tests_equal_one_at_a_time() {
    // The mapper tests the frames that arrived together in one pass: same answers as one by one.
    let (n, dim, w) = (300, 40, 20);
    let data = normalised(n, dim, 12);
    let mut m = Map::new(MapSpec { model: "m".into(), layer: "l".into(), dim }).expect("map");
    for (batch_no, chunk) in data.chunks(5 * dim).enumerate() {
        let seqs: Vec<u64> = (0..chunk.len() / dim).map(|i| (batch_no * 5 + i) as u64).collect();
        for (&s, d) in seqs.iter().zip(chunk.chunks_exact(dim)) {
            m.append(s, 0, d).expect("append");
        }
        let together = m.nearest_older_many(&seqs, w as u64).expect("batch");
        assert_eq!(together.len(), seqs.len());
        for (&s, got) in seqs.iter().zip(&together) {
            let alone = m.nearest_older(s, w as u64).expect("single");
            assert_eq!(got.map(|x| x.seq), alone.map(|x| x.seq), "seq {s}");
            if let (Some(a), Some(b)) = (got, alone) {
                assert!((a.distance - b.distance).abs() <= 1e-6, "seq {s}");
            }
        }
        let threshold = together.iter().flatten().map(|x| x.distance).fold(f32::INFINITY, f32::min);
        let accepted = m.detect_loops(&seqs, w as u64, threshold).expect("detect");
        assert!(
            accepted
                .iter()
                .zip(&together)
                .all(|(a, t)| a.is_some() == t.is_some_and(|t| t.distance <= threshold))
        );
    }
    // Seqs that are not consecutive rows (gathered, not used in place), out of order.
    let scattered = [250u64, 40, 299, 120];
    let got = m.nearest_older_many(&scattered, w as u64).expect("scattered");
    for (&s, g) in scattered.iter().zip(&got) {
        assert_eq!(
            g.map(|x| x.seq),
            m.nearest_older(s, w as u64).expect("single").map(|x| x.seq),
            "seq {s}"
        );
    }
    assert!(matches!(
        m.nearest_older_many(&[5, 10_000], w as u64),
        Err(MapError::UnknownSeq { seq: 10_000, .. })
    ));
    assert_eq!(m.nearest_older_many(&[], w as u64).expect("empty"), Vec::new());
}

#[test]
fn exclusion_window_uses_seq_not_position() {
    // Sparse seqs: 0, 10, 20, ...: with window 15, seq 40 may match 0, 10, 20 (s + 15 < 40) but not 30.
    let dim = 4;
    let mut m = Map::new(MapSpec { model: "m".into(), layer: "l".into(), dim }).expect("map");
    let near = [1.0, 0.0, 0.0, 0.0];
    for (i, s) in [0u64, 10, 20, 30, 40].iter().enumerate() {
        let d = if i == 3 || i == 4 { near } else { [0.0, 1.0, 0.0, 0.0] };
        m.append(*s, 0, &d).expect("append");
    }
    assert_eq!(m.loop_candidates(40, 15), 3);
    let hit = m.nearest_older(40, 15).expect("search").expect("candidate");
    assert_ne!(hit.seq, 30);
    assert_eq!(m.nearest_older(40, 9).expect("search").map(|h| h.seq), Some(30));
    assert_eq!(m.nearest_older(10, 10).expect("search"), None);
    assert_eq!(m.nearest_older(0, 0).expect("search"), None);
}

#[test]
fn knn_by_seq_and_by_descriptor() {
    let (n, dim) = (120, 16);
    let data = normalised(n, dim, 12);
    let m = map_of(&data, dim);
    let all = MatRef::new(&data, n, dim).expect("mat");
    // By seq 60, window 5: all frames with |s - 60| > 5, both directions.
    let got = m.knn_by_seq(60, 4, 5).expect("knn");
    let q = MatRef::new(&data[60 * dim..61 * dim], 1, dim).expect("q");
    let want = knn(q, all, 4, |_, r| r.abs_diff(60) > 5).expect("knn");
    assert_eq!(
        got.iter().map(|x| x.seq).collect::<Vec<_>>(),
        want[0].iter().map(|x| x.index as u64).collect::<Vec<_>>()
    );
    assert!(got.iter().all(|x| x.timestamp_ns == 7 * x.seq));
    // By descriptor: its own record comes first, at distance 0.
    let got = m.knn_by_descriptor(&data[33 * dim..34 * dim], 3).expect("knn");
    assert_eq!(got[0].seq, 33);
    assert_eq!(got[0].distance, 0.0);
    assert_eq!(got.len(), 3);
}

#[test]
fn bad_queries_and_appends() {
    let m = map_of(&normalised(5, 3, 13), 3);
    assert!(matches!(m.knn_by_seq(99, 1, 0), Err(MapError::UnknownSeq { seq: 99, len: 5, .. })));
    assert!(m.knn_by_seq(99, 1, 0).expect_err("unknown").to_string().contains("seqs 0..=4"));
    assert!(matches!(m.detect_loop(99, 0, 1.0), Err(MapError::UnknownSeq { .. })));
    assert!(matches!(m.knn_by_descriptor(&[1.0, 2.0], 1), Err(MapError::Query(_))));
    assert!(matches!(m.knn_by_descriptor(&[1.0, f32::NAN, 0.0], 1), Err(MapError::Query(_))));
    let mut m = m;
    assert!(matches!(m.append(2, 0, &[0.0; 3]), Err(MapError::DuplicateSeq { seq: 2, .. })));
    assert!(matches!(
        m.append(9, 0, &[0.0; 4]),
        Err(MapError::WrongDim { got: 4, expected: 3, .. })
    ));
    assert_eq!(m.len(), 5);
    assert!(matches!(
        Map::new(MapSpec { model: "m".into(), layer: "l".into(), dim: 0 }),
        Err(MapError::ZeroDim { .. })
    ));
}

#[test]
fn the_exclusion_window_applies_within_a_session_only() {
    // session "a": places 0..60; session "b" drives the same route again (its frame i is stored
    // as seq 60 + i and is place i with a little noise)
    let (n, dim, w) = (60usize, 32, 108u64);
    let places = normalised(n, dim, 5);
    let noise = normalised(n, dim, 6);
    let mut m = Map::new(MapSpec { model: "m".into(), layer: "l".into(), dim }).expect("map");
    m.start_session("a", 1).expect("a");
    for (s, d) in places.chunks_exact(dim).enumerate() {
        m.append(s as u64, 0, d).expect("append");
    }
    assert_eq!(m.start_session("b", 2).expect("b").seq_base, 60);
    for (i, (p, e)) in places.chunks_exact(dim).zip(noise.chunks_exact(dim)).enumerate() {
        let d: Vec<f32> = p.iter().zip(e).map(|(a, b)| a + 0.1 * b).collect();
        m.append(60 + i as u64, 0, &d).expect("append");
    }
    // inside session a the window shuts everything out; b's first frame sees all of a
    assert_eq!(m.loop_candidates(59, w), 0);
    assert_eq!(m.loop_candidates(60, w), 60);
    assert_eq!(m.loop_candidates(119, w), 60, "b's own frames stay inside its window");
    assert_eq!(m.loop_candidates(119, 10), 60 + 49);
    assert_eq!(m.nearest_older(59, w).expect("search"), None);
    let seqs: Vec<u64> = (60..120).collect();
    let found = m.nearest_older_many(&seqs, w).expect("search");
    for (i, f) in found.iter().enumerate() {
        assert_eq!(f.map(|f| f.seq), Some(i as u64), "b's frame {i} finds place {i} of a");
    }
    let rows = m.distance_rows(&[60, 61, 119], w).expect("rows");
    assert!(rows.iter().all(|r| r.len() == 60));
    // by seq: the own session's window excludes, another session never does (either way)
    let near = m.knn_by_seq(3, 5, w).expect("knn");
    assert_eq!(near.first().map(|x| x.seq), Some(63), "a's place 3 finds b's frame 3");
    assert!(near.iter().all(|x| x.seq >= 60), "a's own places are all inside its window");
    let near = m.knn_by_seq(63, 5, w).expect("knn");
    assert!(near.iter().all(|x| x.seq < 60) && near[0].seq == 3);
    // a map without sessions is one
    let plain = map_of(&places, dim);
    assert_eq!(plain.loop_candidates(59, w), 0);
    assert!(plain.sessions().is_empty());
    // sessions follow each other: records of no session cannot be adopted
    let mut late = map_of(&places, dim);
    assert!(matches!(late.start_session("x", 0), Err(MapError::BadSession { .. })));
    assert!(matches!(m.start_session("bad name", 0), Err(MapError::SessionName(_))));
}
