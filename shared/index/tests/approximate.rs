//! The compact map: f16 codes, the versioned header (projection id, version 1 refused and
//! migrated), the approximate index (exact re-ranking, its file saved beside the map, checked,
//! rebuilt when it does not match) and the candidate rows for a sequence matcher.

use std::path::Path;

mod common;

use common::{desc, spec};
use dejavu_index::{
    DurableMap, FlushPolicy, IndexKind, IndexOptions, Map, MapError, MapFile, MapFileError,
    MapFormat, Precision, index_path, record_len, record_len_as,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Unit-norm descriptors around `clusters` centres (places seen again), like projected ones.
fn descriptors(n: usize, dim: usize, seed: u64) -> Vec<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let centres: Vec<Vec<f32>> = (0..n / 4 + 1)
        .map(|_| (0..dim).map(|_| rng.random_range(-1.0f32..1.0)).collect())
        .collect();
    (0..n)
        .map(|i| {
            let c = &centres[rng.random_range(0..centres.len()).min(i / 2)];
            let mut d: Vec<f32> = c.iter().map(|x| x + rng.random_range(-0.3f32..0.3)).collect();
            let norm = d.iter().map(|x| x * x).sum::<f32>().sqrt();
            d.iter_mut().for_each(|x| *x /= norm);
            d
        })
        .collect()
}

fn f16_format(projection: &str) -> MapFormat {
    MapFormat { precision: Precision::F16, projection: projection.into() }
}

fn approximate() -> IndexOptions {
    IndexOptions { kind: IndexKind::Approximate, ..IndexOptions::default() }
}

/// A map with the approximate index from its first place, holding `data` as seqs 0, 1, ...
fn approximate_map(data: &[Vec<f32>]) -> Map {
    let mut m = Map::new(spec(data[0].len())).expect("map");
    m.set_index(approximate()).expect("index");
    for (s, d) in data.iter().enumerate() {
        m.append(s as u64, 0, d).expect("append");
    }
    m
}

fn exact_nearest(m: &Map, q: &[f32], k: usize) -> Vec<(u64, f32)> {
    let mut all: Vec<(u64, f32)> = m
        .records()
        .map(|r| {
            let d = q.iter().zip(r.descriptor).map(|(a, b)| f64::from(a - b).powi(2)).sum::<f64>();
            (r.seq, d.sqrt() as f32)
        })
        .collect();
    all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    all.truncate(k);
    all
}

#[test]
fn f16_codes_round_once_and_reload_bit_for_bit() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("map.djv");
    let dim = 48;
    let data = descriptors(30, dim, 1);
    let fmt = f16_format("pca-256-abc");
    {
        let (mut m, _) =
            DurableMap::open_with(&path, &spec(dim), &fmt, FlushPolicy::Never).expect("open");
        for (s, d) in data.iter().enumerate() {
            m.insert(s as u64, s as u64, d).expect("insert");
        }
        let stored = m.map().get(3).expect("stored").descriptor;
        for (a, b) in stored.iter().zip(&data[3]) {
            assert_eq!(*a, half::f16::from_f32(*b).to_f32());
        }
        assert!(matches!(
            m.insert(30, 0, &vec![7.0e4; dim]),
            Err(dejavu_index::InsertError::Rejected(MapError::OutOfRange { seq: 30, .. }))
        ));
    }
    let len = std::fs::metadata(&path).expect("stat").len();
    let header = len - 30 * record_len_as(dim, Precision::F16) as u64;
    assert!(header < 150, "header and session entry: {header} bytes");
    assert!(record_len_as(dim, Precision::F16) < record_len(dim));
    let (live, report) = MapFile::load(&path).expect("load");
    assert_eq!((report.version, report.format), (dejavu_index::FORMAT_VERSION, fmt.clone()));
    let (again, _) =
        DurableMap::open_with(&path, &spec(dim), &fmt, FlushPolicy::Never).expect("reopen");
    for (a, b) in live.records().zip(again.map().records()) {
        assert_eq!(a, b);
    }
    assert_eq!(
        live.knn_by_descriptor(&data[5], 3).expect("knn"),
        again.map().knn_by_descriptor(&data[5], 3).expect("knn")
    );
}

#[test]
fn another_projection_or_precision_is_refused_naming_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("proj.djv");
    drop(DurableMap::open_with(&path, &spec(8), &f16_format("proj-A"), FlushPolicy::Never));
    let before = std::fs::read(&path).expect("read");
    for (fmt, field, a, b) in [
        (f16_format("proj-B"), "projection", "proj-A", "proj-B"),
        (f16_format(""), "projection", "proj-A", "none"),
        (
            MapFormat { precision: Precision::F32, projection: "proj-A".into() },
            "precision",
            "f16",
            "f32",
        ),
    ] {
        let e = DurableMap::open_with(&path, &spec(8), &fmt, FlushPolicy::Never).expect_err(field);
        let msg = e.to_string();
        assert!(matches!(e, MapFileError::Mismatch { .. }), "{msg}");
        assert!(
            msg.contains("proj.djv") && msg.contains(field) && msg.contains(a) && msg.contains(b),
            "{msg}"
        );
    }
    assert_eq!(std::fs::read(&path).expect("read"), before, "the file is not modified");
}

/// A version 1 file as the previous build wrote it (f32 records, no precision or projection).
fn write_v1(path: &Path, dim: usize, rows: &[Vec<f32>]) {
    let (model, layer) = (b"squeezenet1_1", b"pool5");
    let len = 36 + model.len() + layer.len() + 4;
    let mut h = Vec::new();
    h.extend_from_slice(b"DJVUMAP\0");
    h.extend_from_slice(&1u32.to_le_bytes());
    h.extend_from_slice(&(len as u32).to_le_bytes());
    h.extend_from_slice(&(dim as u32).to_le_bytes());
    h.extend_from_slice(&((20 + 4 * dim) as u32).to_le_bytes());
    h.extend_from_slice(&42u64.to_le_bytes());
    h.extend_from_slice(&(model.len() as u16).to_le_bytes());
    h.extend_from_slice(model);
    h.extend_from_slice(&(layer.len() as u16).to_le_bytes());
    h.extend_from_slice(layer);
    let crc = crc32c::crc32c(&h);
    h.extend_from_slice(&crc.to_le_bytes());
    for (s, r) in rows.iter().enumerate() {
        let mut rec = Vec::new();
        rec.extend_from_slice(&(s as u64).to_le_bytes());
        rec.extend_from_slice(&(s as u64 * 10).to_le_bytes());
        r.iter().for_each(|v| rec.extend_from_slice(&v.to_le_bytes()));
        let crc = crc32c::crc32c(&rec);
        rec.extend_from_slice(&crc.to_le_bytes());
        h.extend_from_slice(&rec);
    }
    std::fs::write(path, h).expect("write v1");
}

#[test]
fn a_version_1_map_is_refused_naming_file_and_version_then_migrated() {
    let dir = tempfile::tempdir().expect("tempdir");
    let old = dir.path().join("old.djv");
    let rows = descriptors(12, 6, 2);
    write_v1(&old, 6, &rows);
    let before = std::fs::read(&old).expect("read");
    let e = DurableMap::open(&old, &spec(6), FlushPolicy::Never).expect_err("v1");
    let msg = e.to_string();
    assert!(matches!(e, MapFileError::OldVersion { found: 1, .. }), "{msg}");
    assert!(
        msg.contains("old.djv") && msg.contains("version 1") && msg.contains("migrate"),
        "{msg}"
    );
    assert_eq!(std::fs::read(&old).expect("read"), before, "the file is not modified");
    // read-only inspection still reads it
    let (v1, report) = MapFile::load(&old).expect("load v1");
    assert_eq!((v1.len(), report.version), (12, 1));
    let new = dir.path().join("new.djv");
    let fmt = MapFormat { precision: Precision::F32, projection: String::new() };
    assert_eq!(MapFile::migrate(&old, &new, &fmt).expect("migrate"), 12);
    assert_eq!(std::fs::read(&old).expect("read"), before, "migration leaves the old file");
    let (m, _) = DurableMap::open(&new, &spec(6), FlushPolicy::Never).expect("open migrated");
    for (r, want) in m.map().records().zip(&rows) {
        assert_eq!(r.descriptor, want.as_slice());
    }
    assert!(MapFile::migrate(&old, &new, &fmt).is_err(), "never overwrites");
}

#[test]
fn the_approximate_index_reranks_exactly_and_finds_the_exact_neighbours() {
    let dim = 32;
    let data = descriptors(6000, dim, 3);
    let mut m = approximate_map(&data);
    assert!(m.is_approximate() && m.index_bytes() > 0 && m.screen_bytes() == 0);
    let mut exact = Map::new(spec(dim)).expect("map");
    for (s, d) in data.iter().enumerate() {
        exact.append(s as u64, 0, d).expect("append");
    }
    let (mut hits, mut total) = (0, 0);
    for q in (0..6000).step_by(97) {
        let got = m.knn_by_descriptor(&data[q], 10).expect("knn");
        let want = exact_nearest(&exact, &data[q], 10);
        // every distance returned is the exact one
        for g in &got {
            let d = exact_nearest(&exact, &data[q], 6000)
                .into_iter()
                .find(|w| w.0 == g.seq)
                .expect("a stored place")
                .1;
            assert!((g.distance - d).abs() <= 1e-5, "seq {}: {} vs {d}", g.seq, g.distance);
        }
        hits += got.iter().filter(|g| want.iter().any(|w| w.0 == g.seq)).count();
        total += want.len();
    }
    let recall = hits as f64 / total as f64;
    assert!(recall >= 0.95, "recall@10 {recall}");
    // the loop rule's window is respected
    let near = m.nearest_older_many(&[5000, 5999], 100).expect("loops");
    for (q, n) in [5000u64, 5999].iter().zip(near) {
        let n = n.expect("a candidate");
        assert!(n.seq + 100 < *q);
    }
    // and switching back to exact gives the exact answers
    m.set_index(IndexOptions::exact()).expect("exact");
    assert!(!m.is_approximate() && m.screen_bytes() > 0);
    assert_eq!(
        m.knn_by_descriptor(&data[7], 5).expect("knn"),
        exact.knn_by_descriptor(&data[7], 5).expect("knn")
    );
}

#[test]
fn places_the_graph_has_not_taken_are_searched_exactly_then_taken_in_one_batch() {
    let dim = 32;
    let data = descriptors(3000, dim, 5);
    let mut m = approximate_map(&data[..2900]);
    let pending = m.unindexed();
    assert!(pending < dejavu_index::ANN_BATCH, "{pending} waiting");
    m.index_appended().expect("batch");
    assert_eq!(m.unindexed(), 0);
    // fewer than a batch: held back from the graph, yet each is its own nearest place
    for (s, d) in data.iter().enumerate().skip(2900).take(dejavu_index::ANN_BATCH - 1) {
        m.append(s as u64, 0, d).expect("append");
    }
    assert_eq!(m.unindexed(), dejavu_index::ANN_BATCH - 1);
    for (s, d) in data.iter().enumerate().skip(2900).take(dejavu_index::ANN_BATCH - 1) {
        let got = m.knn_by_descriptor(d, 1).expect("knn");
        assert_eq!((got[0].seq, got[0].distance), (s as u64, 0.0), "place {s}");
    }
    // the loop rule's window holds for them too: the newest place is not its own candidate
    let last = (2900 + dejavu_index::ANN_BATCH - 2) as u64;
    let n = m.nearest_older(last, 10).expect("loops").expect("a candidate");
    assert!(n.seq + 10 < last, "{} inside the window of {last}", n.seq);
    // the append that fills the batch hands it to the graph, which then answers for them as an
    // approximate index does: a concurrent batch leaves about one row in 400 unreached at
    // ef 64 (measured on this data), so nearly all, not all, are found as their own nearest
    m.append(2963, 0, &data[2963]).expect("append");
    assert_eq!(m.unindexed(), 0);
    let found = (2900..2964)
        .filter(|&s| {
            let got = m.knn_by_descriptor(&data[s], 1).expect("knn");
            (got[0].seq, got[0].distance) == (s as u64, 0.0)
        })
        .count();
    assert!(found >= 61, "{found} of 64 found through the graph");
}

#[test]
fn candidate_rows_give_exact_distances_equal_to_the_rows() {
    let dim = 24;
    let data = descriptors(3000, dim, 4);
    let mut m = Map::new(spec(dim)).expect("map");
    for (s, d) in data.iter().enumerate() {
        m.append(s as u64 * 2, 0, d).expect("append");
    }
    let seqs = [40u64, 2000, 5998];
    let rows = m.distance_rows(&seqs, 20).expect("rows");
    for kind in [IndexKind::Exact, IndexKind::Approximate] {
        m.set_index(IndexOptions { kind, ..IndexOptions::default() }).expect("index");
        let cands = m.candidate_rows(&seqs, 20, 8).expect("candidates");
        for ((c, row), &seq) in cands.iter().zip(&rows).zip(&seqs) {
            assert_eq!(c.len(), 8.min(row.len()), "seq {seq}");
            for n in c {
                assert_eq!(n.distance, row[n.index], "{kind}: seq {seq} place {}", n.index);
            }
            assert!(c.windows(2).all(|w| w[0].distance <= w[1].distance));
            if kind == IndexKind::Exact {
                let mut sorted = row.clone();
                sorted.sort_by(f32::total_cmp);
                assert_eq!(c.last().map(|n| n.distance), sorted.get(c.len() - 1).copied());
            }
        }
        // the same frames given by descriptor (as frames that are not stored are), and the
        // distance to any place: the rows' values, bit for bit
        let asked: Vec<(u64, &[f32])> =
            seqs.iter().map(|&s| (s, m.get(s).expect("stored").descriptor)).collect();
        assert_eq!(m.candidate_rows_of(&asked, 20, 8).expect("candidates of"), cands, "{kind}");
        for (&(seq, d), row) in asked.iter().zip(&rows) {
            for (j, &want) in row.iter().enumerate() {
                assert_eq!(m.distance_to(d, j), Some(want), "seq {seq} place {j}");
            }
        }
    }
    assert_eq!(m.distance_to(&data[0], m.len()), None, "past the map's end");
    assert_eq!(m.distance_to(&data[0][..dim - 1], 0), None, "another dimension");
    assert!(m.candidate_rows_of(&[(1, &data[0][..dim - 1])], 0, 3).is_err());
    assert!(matches!(m.candidate_rows(&[1], 0, 3), Err(MapError::UnknownSeq { seq: 1, .. })));
}

#[test]
fn the_index_file_is_reloaded_extended_or_rebuilt_and_no_place_is_lost() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("big.djv");
    let dim = 16;
    let data = descriptors(3000, dim, 5);
    let fmt = f16_format("p");
    // a search effort at which a place the graph holds is found from its own vector: the
    // checks below ask whether the places are in the graph, not how well it ranks (a graph
    // built concurrently leaves a place in a few hundred unreached at the default ef 64)
    let mut opts = approximate();
    (opts.params.expansion_search, opts.params.candidates) = (512, 512);
    let open = || {
        DurableMap::open_indexed(&path, &spec(dim), &fmt, FlushPolicy::Never, opts).expect("open").0
    };
    {
        let mut m = open();
        for (s, d) in data.iter().take(2000).enumerate() {
            m.insert(s as u64, 0, d).expect("insert");
        }
        m.sync().expect("sync saves the index");
    }
    let index = index_path(&path);
    let mut meta = index.clone().into_os_string();
    meta.push(".meta");
    let saved = (std::fs::read(&index).expect("index"), std::fs::read(&meta).expect("meta"));
    {
        let m = open();
        let r = m.index_report().expect("report");
        assert_eq!((r.loaded, r.added, r.refused.clone()), (2000, 0, None), "{r}");
    }
    // an index older than the map: loaded, the rest added
    {
        let mut m = open();
        for (s, d) in data.iter().enumerate().skip(2000) {
            m.insert(s as u64, 0, d).expect("insert");
        }
    }
    std::fs::write(&index, &saved.0).expect("restore");
    std::fs::write(&meta, &saved.1).expect("restore");
    {
        let m = open();
        let r = m.index_report().expect("report");
        assert_eq!((r.loaded, r.added), (2000, 1000), "{r}");
        assert_eq!(m.map().len(), 3000);
        assert_eq!(m.map().knn_by_descriptor(&data[2500], 1).expect("knn")[0].seq, 2500);
    }
    // a corrupt index file: refused naming the file, rebuilt, every place there
    let mut bytes = std::fs::read(&index).expect("index");
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x55;
    std::fs::write(&index, &bytes).expect("corrupt");
    let m = open();
    let r = m.index_report().expect("report").clone();
    assert_eq!((r.loaded, r.added), (0, 3000), "{r}");
    let why = r.refused.clone().expect("refused");
    assert!(why.contains("checksum"), "{why}");
    assert!(r.to_string().contains("big.djv.index"), "{r}");
    assert_eq!(m.map().len(), 3000);
    for q in [0usize, 1999, 2999] {
        assert_eq!(m.map().knn_by_descriptor(&data[q], 1).expect("knn")[0].seq, q as u64);
    }
    drop(m);
    // a missing meta file is refused too, and the index rebuilt
    std::fs::remove_file(&meta).expect("rm meta");
    let m = open();
    let r = m.index_report().expect("report");
    assert!(r.refused.as_deref().is_some_and(|w| w.contains("missing")), "{r}");
    assert_eq!(r.added, 3000);
}

#[test]
fn auto_is_exact_for_small_maps() {
    let mut m = Map::new(spec(8)).expect("map");
    m.set_index(IndexOptions::default()).expect("auto");
    for s in 0..100 {
        m.append(s, 0, &desc(s, 8)).expect("append");
    }
    assert!(!m.is_approximate());
    assert!(IndexKind::Auto.approximate_at(dejavu_index::AUTO_MIN_PLACES, 256));
    assert!(!IndexKind::Auto.approximate_at(dejavu_index::AUTO_MIN_PLACES, 50_176));
    assert_eq!("approximate".parse::<IndexKind>(), Ok(IndexKind::Approximate));
    assert!("hnsw".parse::<IndexKind>().is_err());
}

#[test]
fn a_graph_of_leading_values_reranks_on_all_of_them_and_another_choice_rebuilds_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("lead.djv");
    let dim = 32;
    let data = descriptors(3000, dim, 9);
    let fmt = f16_format("p");
    let with = |lead| {
        let mut o = approximate();
        (o.params.expansion_search, o.params.candidates) = (256, 256);
        o.params.leading_values = lead;
        o
    };
    let open = |lead| {
        DurableMap::open_indexed(&path, &spec(dim), &fmt, FlushPolicy::Never, with(lead))
            .expect("open")
            .0
    };
    {
        let mut m = open(Some(8));
        for (s, d) in data.iter().enumerate() {
            m.insert(s as u64, 0, d).expect("insert");
        }
        m.sync().expect("sync saves the index");
        // every returned distance is the exact one over all 32 values
        let stored = m.map();
        for q in [3usize, 1500, 2999] {
            let got = stored.knn_by_descriptor(&data[q], 5).expect("knn");
            let all = exact_nearest(stored, &data[q], 3000);
            for g in &got {
                let d = all.iter().find(|w| w.0 == g.seq).expect("a stored place").1;
                assert!((g.distance - d).abs() <= 1e-5, "seq {}: {} vs {d}", g.seq, g.distance);
            }
            assert_eq!(got[0].seq, q as u64, "a place is its own nearest");
        }
    }
    let (map, created) = {
        let (m, r) = MapFile::load(&path).expect("load");
        (m, r.created_unix_ns)
    };
    match dejavu_index::index_file_state(&map, created, &index_path(&path)) {
        dejavu_index::IndexFileState::Saved(i) => assert_eq!((i.dim, i.graph_dim), (32, 8)),
        other => panic!("{other:?}"),
    }
    let m = open(Some(8));
    let r = m.index_report().expect("report");
    assert_eq!((r.loaded, r.added, r.refused.clone()), (3000, 0, None), "{r}");
    drop(m);
    // a graph of all the values asked for: the saved one is refused saying why, and rebuilt
    let m = open(None);
    let r = m.index_report().expect("report");
    assert_eq!((r.loaded, r.added), (0, 3000), "{r}");
    let why = r.refused.clone().expect("refused");
    assert!(why.contains("8-d vectors of 32-d places"), "{why}");
    assert_eq!(m.map().knn_by_descriptor(&data[77], 1).expect("knn")[0].seq, 77);
}
