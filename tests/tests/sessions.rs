//! Multi-session maps with the real processes (docs/MAPFILE.md, Sessions): two `dejavu up` runs
//! on one map file, `--session a` over Corridor's reference folder then `--session b` over its
//! query folder. The records carry their sessions, session b's frames are stored after session
//! a's (the seqs of one stream of both), its closures are flagged as across sessions, and its
//! first frames are judged against the whole of session a (the exclusion window applies within
//! a session only), so an early query frame closes on the start of the reference run. Then
//! `dejavu map info`, `compact` and `merge` on that map, a session name reused out of turn, a
//! bad session name, a map file of the previous format version, and a mapper killed in the
//! second session (restarted into the same session, nothing lost); and `source.session_per_folder`,
//! one `dejavu up` storing each folder, or each traversal of a two-run manifest, as a session
//! of its own.

use std::path::Path;
use std::process::{Command, Output, Stdio};

use dejavu_client::{LoopClosure, NO_SESSION, decision};
use dejavu_tests::{TestPipeline, bin_dir, repo_root};

/// The shipped config's window: inside one stream, query frame q may match reference frames
/// up to q + 2 only.
const WINDOW: u64 = 108;
/// Frames of each Corridor run.
const RUN: u64 = 111;

/// Points the config's source at one of Corridor's folders.
fn use_folder(p: &TestPipeline, folder: &str) {
    let r = repo_root().display().to_string();
    let text = std::fs::read_to_string(&p.config).expect("read the config");
    let mut out = String::new();
    for line in text.lines() {
        if line.starts_with("folders = ") {
            out.push_str(&format!("folders = [\"{r}/data/corridor/{folder}\"]\n"));
        } else {
            out.push_str(line);
            out.push('\n');
        }
    }
    std::fs::write(&p.config, out).expect("write the config");
}

/// `dejavu map ARGS...`.
fn dejavu_map(args: &[&dyn AsRef<std::ffi::OsStr>]) -> Output {
    let mut cmd = Command::new(bin_dir().join("dejavu"));
    cmd.arg("map").stdout(Stdio::piped()).stderr(Stdio::piped());
    for a in args {
        cmd.arg(a);
    }
    cmd.output().expect("run dejavu map")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// The last decision of each query seq (a frame may be published again after a restart).
fn by_seq(all: &[LoopClosure]) -> std::collections::BTreeMap<u64, LoopClosure> {
    all.iter().map(|c| (c.query_seq, *c)).collect()
}

/// The test pipeline's map file, loaded, after checking that its session table is `want`
/// (name, first seq).
fn with_sessions(p: &TestPipeline, want: &[(&str, u64)]) -> dejavu_index::Map {
    let (map, _) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let names: Vec<(&str, u64)> =
        map.sessions().iter().map(|s| (s.name.as_str(), s.seq_base)).collect();
    assert_eq!(names, want, "{}", p.map_file.display());
    map
}

/// A decision of the second session's frame, judged against every place of the first: neither
/// inside the exclusion window nor short of candidates.
fn judged_against_the_whole_first_session(c: &LoopClosure) {
    assert_eq!(c.query_session, 1, "{c:?}");
    assert!(
        c.status != decision::INSIDE_EXCLUSION_WINDOW && c.status != decision::TOO_FEW_CANDIDATES,
        "frame {} of the second session: {}",
        c.query_seq - RUN,
        c.status_name()
    );
}

#[test]
fn two_runs_are_two_sessions_and_the_second_sees_the_whole_first() {
    let p = TestPipeline::with_mapper("sessions", "", &format!("exclude_window = {WINDOW}\n"));
    use_folder(&p, "ref");
    let a = by_seq(&p.up_session("a").seen.decisions);
    use_folder(&p, "query");
    let b = by_seq(&p.up_session("b").seen.decisions);

    // the records carry their sessions; b's frame n is stored as seq 111 + n
    let map = with_sessions(&p, &[("a", 0), ("b", RUN)]);
    assert_eq!(map.len() as u64, 2 * RUN);
    for r in map.records() {
        assert_eq!(r.session, u32::from(r.seq >= RUN), "seq {}", r.seq);
    }
    assert_eq!(a.keys().copied().collect::<Vec<_>>(), (0..RUN).collect::<Vec<_>>());
    assert_eq!(b.keys().copied().collect::<Vec<_>>(), (RUN..2 * RUN).collect::<Vec<_>>());

    // session a: the window shuts (nearly) everything out, nothing crosses sessions
    assert!(a.values().all(|c| c.query_session == 0 && !c.cross_session()));
    // session b: every frame is judged against all of session a from its first frame on
    for c in b.values() {
        judged_against_the_whole_first_session(c);
        assert!(c.match_session == 0 && c.cross_session(), "{c:?}");
        assert!(c.match_seq < RUN, "b's own places stay inside its window: {c:?}");
    }
    let closed: Vec<&LoopClosure> = b.values().filter(|c| c.is_accepted()).collect();
    assert!(closed.len() as u64 >= RUN / 2, "b closes {} of {RUN} frames", closed.len());
    // Corridor's query frame q is at reference place q (±2; frames 0-7 are nearest to 7-8,
    // docs/algorithms/sequence.md): an early frame of b closes on the start of a
    let early = closed.iter().find(|c| c.query_seq - RUN < 30 && c.match_seq < 30);
    assert!(
        early.is_some(),
        "no closure of b's first 30 frames on a's first 30 places: {:?}",
        b.values()
            .take(30)
            .map(|c| (c.query_seq - RUN, c.match_seq, c.status_name()))
            .collect::<Vec<_>>()
    );

    // map info: both sessions, their counts and seq ranges
    let info = dejavu_map(&[&"info", &p.map_file]);
    let out = text(&info);
    assert!(info.status.success(), "{out}");
    assert!(out.contains("format version 4") && out.contains("sessions       2"), "{out}");
    // one link per accepted closure, each from a place of b to one of a
    let links = map.links().to_vec();
    assert_eq!(links.len(), closed.len(), "{out}");
    assert!(links.iter().all(|l| l.seq >= RUN && l.to < RUN), "{links:?}");
    assert!(out.contains(&format!("links          {} ", links.len())), "{out}");
    let row = |id: u32, name: &str, seqs: &str| {
        out.lines().any(|l| {
            let w: Vec<&str> = l.split_whitespace().collect();
            w.first() == Some(&id.to_string().as_str())
                && w.get(1) == Some(&name)
                && w.get(3) == Some(&"111")
                && w.get(4) == Some(&seqs)
        })
    };
    assert!(row(0, "a", "0..=110") && row(1, "b", "111..=221"), "{out}");

    // compact drops only what it is asked; merge keeps both maps' sessions, seqs unique
    let only_a = p.dir.path().join("only-a.djm");
    let c = dejavu_map(&[&"compact", &p.map_file, &"--out", &only_a, &"--drop-session", &"b"]);
    assert!(c.status.success(), "{}", text(&c));
    let (ma, _) = dejavu_index::MapFile::load(&only_a).expect("loads");
    assert_eq!((ma.len() as u64, ma.sessions().len()), (RUN, 1));
    assert_eq!(ma.links(), [], "every link touches one of b's places");
    let copy = p.dir.path().join("copy.djm");
    let c = dejavu_map(&[&"compact", &p.map_file, &"--out", &copy]);
    assert!(c.status.success(), "{}", text(&c));
    assert_eq!(dejavu_index::MapFile::load(&copy).expect("loads").0.links(), links);
    let merged = p.dir.path().join("merged.djm");
    let m = dejavu_map(&[&"merge", &only_a, &p.map_file, &"--out", &merged]);
    assert!(m.status.success(), "{}", text(&m));
    assert!(text(&m).contains("shifted up by 111"), "{}", text(&m));
    let (mm, _) = dejavu_index::MapFile::load(&merged).expect("loads");
    let names: Vec<(&str, u64)> =
        mm.sessions().iter().map(|s| (s.name.as_str(), s.seq_base)).collect();
    assert_eq!(names, [("a", 0), ("a-2", RUN), ("b", 2 * RUN)]);
    assert_eq!(mm.len() as u64, 3 * RUN);
    let shifted: Vec<dejavu_index::Link> =
        links.iter().map(|l| dejavu_index::Link { seq: l.seq + RUN, to: l.to + RUN }).collect();
    assert_eq!(mm.links(), shifted, "the second map's links, shifted with its seqs");
    let info = text(&dejavu_map(&[&"info", &merged]));
    assert!(info.contains(&format!("links          {} ", links.len())), "{info}");
    for (i, r) in map.records().enumerate() {
        assert_eq!(mm.record_at(RUN as usize + i).map(|x| x.descriptor), Some(r.descriptor));
    }
    let again = dejavu_map(&[&"merge", &only_a, &p.map_file, &"--out", &merged]);
    assert!(!again.status.success(), "merge never overwrites");

    // a session name of an earlier session is refused naming it and the file (untouched)
    let before = std::fs::read(&p.map_file).expect("read");
    let (st, err) = p.up_to_end_with(&["--session", "a"]);
    assert!(!st.success(), "session a again after b: {err}");
    assert!(err.contains("session 'a'") && err.contains("map.djm"), "{err}");
    assert_eq!(std::fs::read(&p.map_file).expect("read"), before, "the map is not modified");
    // no match at all has no session
    assert!(a.values().filter(|c| c.matched().is_none()).all(|c| c.match_session == NO_SESSION));
}

/// One `dejavu up --session run` of a per-folder source over Corridor's two runs, one client
/// across both (the mapper stops and starts between them): the map holds `run.ref` then
/// `run.query`, every frame is decided, and the query run is judged against the whole
/// reference run, as two runs are, closing at least half its frames. The map, loaded.
fn up_as_sessions_ref_and_query(p: &TestPipeline) -> dejavu_index::Map {
    let seen = by_seq(&p.up_session("run").seen.decisions);
    let map = with_sessions(p, &[("run.ref", 0), ("run.query", RUN)]);
    assert_eq!(map.len() as u64, 2 * RUN);
    assert_eq!(seen.keys().copied().collect::<Vec<_>>(), (0..2 * RUN).collect::<Vec<_>>());
    let query: Vec<&LoopClosure> = seen.values().filter(|c| c.query_seq >= RUN).collect();
    query.iter().for_each(|c| judged_against_the_whole_first_session(c));
    let closed = query.iter().filter(|c| c.is_accepted()).count() as u64;
    assert!(closed >= RUN / 2, "the query run closes {closed} of {RUN} frames");
    map
}

#[test]
fn session_per_folder_maps_each_folder_as_a_session_and_a_rerun_skips_the_stored_one() {
    let p = TestPipeline::with_mapper(
        "perfolder",
        "session_per_folder = true",
        &format!("exclude_window = {WINDOW}\n"),
    );
    let map = up_as_sessions_ref_and_query(&p);

    // again in the same sessions: the reference folder's is stored in full (skipped), the
    // query folder's is the map's newest (continued: every frame already there)
    let (st, err) = p.up_to_end_with(&["--session", "run"]);
    assert!(st.success(), "{err}");
    assert!(err.contains("skipped") && err.contains("\"run.ref\""), "{err}");
    assert!(err.contains("as session run.query"), "{err}");
    let (again, _) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    assert_eq!((again.len(), again.sessions().len()), (map.len(), 2));
}

/// A manifest in the test's folder over Corridor's bundled folders: two-run (reference `ref`,
/// query `query`, frame-aligned), or single-run over `ref` alone.
fn corridor_manifest(p: &TestPipeline, kind: &str) -> std::path::PathBuf {
    let r = repo_root().display().to_string();
    let path = p.dir.path().join(format!("corridor-{kind}.toml"));
    let body = match kind {
        "two-run" => format!(
            "reference = \"{r}/data/corridor/ref\"\nquery = \"{r}/data/corridor/query\"\nground_truth = \"same-index\"\n"
        ),
        _ => {
            std::fs::write(p.dir.path().join("pairs.txt"), "").expect("write the pairs");
            format!(
                "images = \"{r}/data/corridor/ref\"\nground_truth = \"pairs.txt\"\nexclude_recent = 10\n"
            )
        }
    };
    std::fs::write(&path, format!("name = \"corridor\"\nkind = \"{kind}\"\n{body}"))
        .expect("write the manifest");
    path
}

#[test]
fn session_per_folder_maps_a_manifests_reference_and_query_as_two_sessions() {
    let p = TestPipeline::with_mapper(
        "permanifest",
        "session_per_folder = true",
        &format!("exclude_window = {WINDOW}\n"),
    );
    let manifest = corridor_manifest(&p, "two-run");
    p.replace_corridor_folders(&format!("manifest = \"{}\"", manifest.display()));
    let map = up_as_sessions_ref_and_query(&p);

    // one traversal of a single-run manifest does not exist: ingest's error names the key
    let single = corridor_manifest(&p, "single-run");
    let text = std::fs::read_to_string(&p.config).expect("read the config");
    let text = text
        .replace(&manifest.display().to_string(), &single.display().to_string())
        .replace("session_per_folder = true", "traversal = \"reference\"");
    std::fs::write(&p.config, text).expect("write the config");
    let (st, err) = p.up_to_end_with(&["--session", "single"]);
    assert!(!st.success(), "{err}");
    assert!(err.contains("source.traversal") && err.contains("single-run"), "{err}");
    let (after, _) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    assert_eq!(after.len(), map.len(), "nothing stored, nothing lost");
}

#[test]
fn a_bad_session_name_is_refused_before_anything_starts() {
    let p = TestPipeline::with_mapper("badsession", "", &format!("exclude_window = {WINDOW}\n"));
    for bad in ["two words", "", "_a", &"x".repeat(65)] {
        let (st, err) = p.up_to_end_with(&["--session", bad]);
        assert!(!st.success(), "--session {bad:?} accepted");
        assert!(err.contains("--session") && err.contains("mapper.session"), "{err}");
        assert!(!p.map_file.exists(), "no map file for a refused run");
    }
}

/// A map file of format version 2 (before sessions), records `seqs` of `dim` values.
fn write_v2(path: &Path, dim: u32, seqs: &[u64]) {
    let (model, layer) = ("squeezenet", "pool5");
    let len = 46 + model.len() + layer.len();
    let mut h = Vec::new();
    h.extend_from_slice(b"DJVUMAP\0");
    h.extend_from_slice(&2u32.to_le_bytes());
    h.extend_from_slice(&(len as u32).to_le_bytes());
    h.extend_from_slice(&dim.to_le_bytes());
    h.extend_from_slice(&(20 + 4 * dim).to_le_bytes());
    h.extend_from_slice(&42u64.to_le_bytes());
    h.extend_from_slice(&1u32.to_le_bytes());
    for name in [model, layer, ""] {
        h.extend_from_slice(&(name.len() as u16).to_le_bytes());
        h.extend_from_slice(name.as_bytes());
    }
    let sum = crc(&h);
    h.extend_from_slice(&sum.to_le_bytes());
    for &s in seqs {
        let mut r = Vec::new();
        r.extend_from_slice(&s.to_le_bytes());
        r.extend_from_slice(&(s * 10).to_le_bytes());
        for i in 0..dim {
            r.extend_from_slice(&(((s + u64::from(i)) % 7) as f32 / 7.0).to_le_bytes());
        }
        let c = crc(&r);
        r.extend_from_slice(&c.to_le_bytes());
        h.extend_from_slice(&r);
    }
    std::fs::write(path, h).expect("write the v2 map");
}

/// CRC-32C (Castagnoli), bit by bit: the map file's checksum.
fn crc(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 { (c >> 1) ^ 0x82F6_3B78 } else { c >> 1 };
        }
    }
    !c
}

#[test]
fn a_map_of_the_previous_format_is_refused_with_the_command_that_migrates_it() {
    let p = TestPipeline::with_mapper("oldmap", "", &format!("exclude_window = {WINDOW}\n"));
    write_v2(&p.map_file, 512, &[0, 1, 2]);
    let before = std::fs::read(&p.map_file).expect("read");
    let (st, err) = p.up_to_end_with(&["--session", "new"]);
    assert!(!st.success(), "a version 2 map accepted: {err}");
    assert!(
        err.contains("map.djm") && err.contains("version 2") && err.contains("dejavu map compact"),
        "{err}"
    );
    assert_eq!(std::fs::read(&p.map_file).expect("read"), before, "the file is not modified");
    let info = dejavu_map(&[&"info", &p.map_file]);
    let out = text(&info);
    assert!(info.status.success() && out.contains("format version 2"), "{out}");
    assert!(out.lines().any(|l| l.split_whitespace().nth(1) == Some("unnamed")), "{out}");
    let new = p.dir.path().join("migrated.djm");
    let c = dejavu_map(&[&"compact", &p.map_file, &"--out", &new]);
    assert!(c.status.success(), "{}", text(&c));
    let (m, report) = dejavu_index::MapFile::load(&new).expect("loads");
    assert_eq!((report.version, m.len(), m.sessions()[0].name.as_str()), (4, 3, "unnamed"));
    assert_eq!(std::fs::read(&p.map_file).expect("read"), before, "the old file stays");

    // compact in place: a torn tail (no acknowledged record) is dropped, every record kept,
    // the index file beside it (it described the old file) removed
    let mut bytes = std::fs::read(&new).expect("read");
    let records = bytes.len();
    bytes.extend_from_slice(&[0x5a; 17]);
    std::fs::write(&new, &bytes).expect("write");
    let index = dejavu_index::index_path(&new);
    std::fs::write(&index, b"stale").expect("write");
    let info = dejavu_map(&[&"info", &new]);
    assert!(text(&info).contains("torn tail      17 bytes"), "{}", text(&info));
    let c = dejavu_map(&[&"compact", &new]);
    assert!(c.status.success(), "{}", text(&c));
    let (again, report) = dejavu_index::MapFile::load(&new).expect("loads");
    assert_eq!((again.len(), report.torn_tail), (3, None));
    assert_eq!(std::fs::metadata(&new).expect("stat").len() as usize, records);
    assert!(!index.exists(), "the stale index file is removed");
    let rows = |m: &dejavu_index::Map| -> Vec<(u64, Vec<f32>)> {
        m.records().map(|r| (r.seq, r.descriptor.to_vec())).collect()
    };
    assert_eq!(rows(&again), rows(&m));
}

/// Names the session in the config (`mapper.session`), as `dejavu up --session` does for a run.
fn config_session(p: &TestPipeline, name: &str) {
    let text = std::fs::read_to_string(&p.config).expect("read the config");
    let out: Vec<String> =
        text.lines()
            .map(|l| {
                if l.starts_with("session = ") { format!("session = \"{name}\"") } else { l.into() }
            })
            .collect();
    std::fs::write(&p.config, out.join("\n") + "\n").expect("write the config");
}

#[test]
fn a_mapper_killed_in_the_second_session_is_restarted_into_it_and_loses_nothing() {
    let p = TestPipeline::with_mapper("sesskill", "", &format!("exclude_window = {WINDOW}\n"));
    use_folder(&p, "ref");
    config_session(&p, "a");
    let (st, err) = p.up_to_end();
    assert!(st.success(), "session a: {st}\n{err}");
    use_folder(&p, "query");
    config_session(&p, "b");
    // every seq of both sessions once (0..222), no frame of b acknowledged as stored twice
    dejavu_tests::faults::signal_in(&p, "dejavu-mapper", 0, 40, libc::SIGKILL);
    // the restarted mapper continued session b
    let map = with_sessions(&p, &[("a", 0), ("b", RUN)]);
    for r in map.records() {
        assert_eq!(r.session, u32::from(r.seq >= RUN), "seq {}", r.seq);
    }
}
