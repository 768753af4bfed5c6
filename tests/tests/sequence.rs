//! The sequence matcher in the live system, real processes end to end: every stored frame gets
//! one decision (accepted on `{prefix}/closures`, rejected with its status on
//! `{prefix}/candidates`) equal to what dejavu-sequence decides offline on the same frames
//! (descriptors read back from the map file, rows computed by `Map::distance_rows` in one
//! batch); a mapper killed with SIGKILL and restarted rebuilds the matcher from the map and
//! changes no decision, and the map file holds each accepted closure's link once; a mapper
//! restarted over a map far longer than its replay keeps the links of the frames it does not
//! replay, so that a route driven again keeps closing as in an unbroken run; a ROS 2 bag whose
//! recording lost frames (written by the independent Python writer, stamped as the camera took
//! them) with `mapper.frame_gaps = "stamps"` gets the decisions of the offline matcher told each
//! gap; bad `[mapper.sequence]` values are refused naming the key.

use std::collections::BTreeMap;

use dejavu_client::{Client, LoopClosure, Options};
use dejavu_index::{Link, Map};
use dejavu_protocol::{NO_SEQ, decision};
use dejavu_sequence::{Decision, Lookahead, SequenceMatcher};
use dejavu_tests::process::children_of;
use dejavu_tests::{TestPipeline, find_processes, follow, signal};

/// The exclusion window of these runs, the shipped config's: query frame 111+q may match the
/// reference frames up to q+2.
const WINDOW: u64 = 108;
const FRAMES: u64 = 222;

/// A client of `p`'s run subscribed to the closures, the candidates and the acks.
fn connect(p: &TestPipeline) -> Client {
    p.connect(Options { candidates: true, ..Options::ALL })
}

/// What the decision of a frame is made of (everything but the stamps).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Verdict {
    status: u32,
    match_seq: u64,
    distance: f32,
    score: f32,
    confidence: f64,
    velocity: f32,
    length: u32,
}

impl From<&LoopClosure> for Verdict {
    fn from(c: &LoopClosure) -> Self {
        Self {
            status: c.status,
            match_seq: c.match_seq,
            distance: c.distance,
            score: c.score,
            confidence: c.confidence,
            velocity: c.velocity,
            length: c.length,
        }
    }
}

/// Offline: the map file read back, each frame's row to the places older than the window (all
/// rows in one batch), the sequence matcher run over them in seq order, each accepted closure
/// linking its frame's place to its match.
fn offline(p: &TestPipeline) -> BTreeMap<u64, Verdict> {
    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let seqs: Vec<u64> = map.records().map(|r| r.seq).collect();
    assert_eq!(seqs, (0..FRAMES).collect::<Vec<_>>(), "the map holds every frame ({report})");
    unbroken(p, &map).0
}

/// An unbroken run of the sequence matcher over every frame of `map`, as one mapper process
/// that never stopped decides them (rows of the places older than the window, the history
/// started afresh at a session's first frame, each accepted closure linking its frame's place
/// to its match): each frame's decision, and the links in the order they were made.
fn unbroken(p: &TestPipeline, map: &Map) -> (BTreeMap<u64, Verdict>, Vec<Link>) {
    unbroken_told(p, map, &vec![1; map.len()])
}

/// [`unbroken`] with the matcher told the frames elapsed before each frame of `map`
/// (`SequenceMatcher::push_elapsed`, `Lookahead::record_elapsed`).
fn unbroken_told(
    p: &TestPipeline,
    map: &Map,
    elapsed: &[u32],
) -> (BTreeMap<u64, Verdict>, Vec<Link>) {
    let cfg = p.load_config();
    let seqs: Vec<u64> = map.records().map(|r| r.seq).collect();
    let rows =
        map.distance_rows(&seqs, cfg.mapper.exclude_window).expect("the distance rows compute");
    let mut m = SequenceMatcher::new(cfg.mapper.sequence).expect("the matcher builds");
    let mut ahead = Lookahead::new(&cfg.mapper.sequence);
    let mut dist = |&i: &usize, place: usize| rows[i][place];
    let (mut done, mut out, mut links) = (Vec::new(), BTreeMap::new(), Vec::new());
    // as the mapper does: a decision made final, its accepted closure linking the frame's
    // place to its match
    let mut finish = |m: &mut SequenceMatcher, done: &mut Vec<(usize, Decision)>| {
        for (i, d) in done.drain(..) {
            let seq = seqs[i];
            if let Some(c) = d.accepted() {
                m.link(i, c.index);
                let to = map.record_at(c.index).map_or(NO_SEQ, |r| r.seq);
                links.push(Link { seq, to });
            }
            out.insert(seq, verdict(map, &d));
        }
    };
    let mut session = None;
    for (i, (&seq, row)) in seqs.iter().zip(&rows).enumerate() {
        let now = map.session_of(seq).map(|s| s.id);
        if session.is_some() && now != session {
            ahead.flush(&mut dist, &mut done);
            finish(&mut m, &mut done);
            m.reset();
        }
        session = now;
        let d = m.push_elapsed(row, elapsed[i]).expect("the matcher takes the row");
        ahead.record_elapsed(i, d, row.len(), (true, elapsed[i]), &mut dist, &mut done);
        finish(&mut m, &mut done);
    }
    ahead.flush(&mut dist, &mut done);
    finish(&mut m, &mut done);
    (out, links)
}

/// A decision as the client sees it.
fn verdict(map: &Map, d: &Decision) -> Verdict {
    match d.best {
        None => Verdict {
            status: decision::INSIDE_EXCLUSION_WINDOW,
            match_seq: NO_SEQ,
            distance: 0.0,
            score: 0.0,
            confidence: 0.0,
            velocity: 0.0,
            length: 0,
        },
        Some(c) => {
            let code = decision::ALL
                .into_iter()
                .find(|&k| decision::name(k) == d.status.name())
                .unwrap_or_else(|| panic!("no wire code for {}", d.status));
            Verdict {
                status: code,
                match_seq: map.record_at(c.index).map_or(NO_SEQ, |r| r.seq),
                distance: c.distance,
                score: c.score,
                confidence: c.confidence,
                velocity: c.velocity,
                length: c.length,
            }
        }
    }
}

/// Each seq's decisions, checked to agree with each other (a republished one is the same).
fn by_seq(decisions: &[LoopClosure]) -> BTreeMap<u64, Verdict> {
    let mut out: BTreeMap<u64, Verdict> = BTreeMap::new();
    for c in decisions {
        c.check_version().expect("the decision speaks this protocol version");
        let v = Verdict::from(c);
        if let Some(before) = out.insert(c.query_seq, v) {
            assert_eq!(before, v, "seq {}: two different decisions", c.query_seq);
        }
    }
    out
}

fn assert_same(live: &BTreeMap<u64, Verdict>, want: &BTreeMap<u64, Verdict>, what: &str) {
    assert_eq!(live.len(), want.len(), "{what}: one decision per frame");
    for (seq, w) in want {
        assert_eq!(live.get(seq), Some(w), "{what}: seq {seq}");
    }
}

#[test]
fn live_decisions_equal_the_offline_sequence_matcher() {
    let p = TestPipeline::with_mapper("seq-live", "", &format!("exclude_window = {WINDOW}\n"));
    let client = connect(&p);
    let run = follow(&client, &mut p.up_command(), |_| {}).seen;
    let want = offline(&p);
    let accepted = want.values().filter(|v| v.status == decision::ACCEPTED).count();
    assert!(accepted >= 40, "the query run closes loops: {accepted} accepted offline");
    let rejected_with_a_place =
        want.values().filter(|v| v.status != decision::ACCEPTED && v.match_seq != NO_SEQ).count();
    assert!(
        rejected_with_a_place > 0
            && want.values().any(|v| v.status == decision::INSIDE_EXCLUSION_WINDOW),
        "rejections of several kinds offline"
    );
    assert_eq!(run.decisions.len() as u64, FRAMES, "one message per frame, none twice");
    for c in &run.decisions {
        assert_eq!(
            c.is_accepted(),
            c.status == decision::ACCEPTED,
            "seq {}: accepted on closures, rejected on candidates",
            c.query_seq
        );
    }
    assert_same(&by_seq(&run.decisions), &want, "live");
    drop(client);
}

#[test]
fn a_restarted_mapper_changes_no_decision() {
    let p = TestPipeline::with_mapper("seq-restart", "", &format!("exclude_window = {WINDOW}\n"));
    let client = connect(&p);
    let mut killed = false;
    // Killed in the query run, while loops are being closed: the restarted mapper must rebuild
    // the paths that lead into them from the map.
    let run = follow(&client, &mut p.up_command(), |seen| {
        if !killed && seen.decisions.len() >= 150 {
            let children = children_of(seen.pid);
            let pids: Vec<i32> = find_processes(&["dejavu-mapper", "--config"])
                .into_iter()
                .filter(|pid| children.contains(pid))
                .collect();
            assert_eq!(pids.len(), 1, "one mapper of this run: {pids:?}");
            signal(pids[0], libc::SIGKILL);
            killed = true;
        }
    });
    assert!(killed, "the run ended before 150 decisions");
    assert!(
        run.stderr.contains("sequence matcher state rebuilt"),
        "the restarted mapper replayed the map:\n{}",
        run.stderr
    );
    assert_same(&by_seq(&run.seen.decisions), &offline(&p), "across the restart");
    // the map file holds the link of every accepted closure once, whether decided before the
    // kill or (stored, never tested) by the restarted mapper's replay
    let (map, _) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    assert_eq!(map.links(), unbroken(&p, &map).1, "each closure's link once, in seq order");
    drop(client);
}

/// Frames of one pass of the looping route of
/// [`a_restarted_mapper_keeps_the_links_of_the_frames_it_does_not_replay`] (the first images of
/// Corridor's reference run), and its exclusion window.
const PASS: u64 = 60;
const PASS_WINDOW: u64 = 30;

/// Sets `key = value` in the config's `[source]` section (an existing key's line replaced).
fn set_source(p: &TestPipeline, key: &str, value: &str) {
    let text = std::fs::read_to_string(&p.config).expect("read the config");
    let mut out: Vec<String> =
        text.lines().filter(|l| !l.starts_with(&format!("{key} = "))).map(str::to_owned).collect();
    let at = out.iter().position(|l| l == "[source]").expect("a [source] section") + 1;
    out.insert(at, format!("{key} = {value}"));
    std::fs::write(&p.config, out.join("\n") + "\n").expect("write the config");
}

#[test]
fn a_restarted_mapper_keeps_the_links_of_the_frames_it_does_not_replay() {
    // A route of 60 images driven again and again (the same images each pass): four passes in
    // session a, then a second `dejavu up` over the same map, session b, one more pass. The
    // restarted mapper replays 20 of the map's 240 frames: without the map's links it would
    // know only those frames' links and count the earlier passes' places as chance in the null.
    let mapper = format!("exclude_window = {PASS_WINDOW}\nreplay_frames = 20\n");
    let p = TestPipeline::with_mapper("seq-links", "", &mapper);
    let route = dejavu_tests::copy_corridor(&p.dir.path().join("route"), PASS as usize, |_, b| b);
    p.replace_corridor_folders(&format!("folders = [\"{}\"]", route.display()));
    set_source(&p, "loop", "true");
    set_source(&p, "max_frames", &(4 * PASS).to_string());
    let a = p.up_session("a").seen;
    set_source(&p, "max_frames", &PASS.to_string());
    let b = p.up_session("b");
    // the log's fields without their colours
    let mut log = String::new();
    let mut esc = false;
    for ch in b.stderr.chars() {
        match (esc, ch) {
            (false, '\x1b') => esc = true,
            (true, 'm') => esc = false,
            (false, c) => log.push(c),
            (true, _) => {}
        }
    }
    assert!(
        log.lines().any(|l| l.contains("rebuilt from the map's links and last frames")
            && l.contains("frames=20 of=240")),
        "the second run's mapper replayed 20 of the map's 240 frames:\n{log}"
    );
    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let names: Vec<(&str, u64)> =
        map.sessions().iter().map(|s| (s.name.as_str(), s.seq_base)).collect();
    assert_eq!(names, [("a", 0), ("b", 4 * PASS)], "{report}");
    assert_eq!(map.len() as u64, 5 * PASS, "{report}");
    let (want, links) = unbroken(&p, &map);
    let (want_a, want_b): (BTreeMap<u64, Verdict>, BTreeMap<u64, Verdict>) =
        want.into_iter().partition(|(s, _)| *s < 4 * PASS);
    let b = b.seen;
    let live_b = b.decisions.iter().filter(|c| c.is_accepted()).count();
    let unbroken_b = want_b.values().filter(|v| v.status == decision::ACCEPTED).count();
    eprintln!("session b closes {live_b} of {PASS} frames live, {unbroken_b} in an unbroken run");
    assert_same(&by_seq(&a.decisions), &want_a, "session a");
    assert_same(&by_seq(&b.decisions), &want_b, "session b, after the restart");
    assert_eq!(map.links(), links, "each closure's link once, in seq order");
    let per_pass: Vec<usize> = (0..5)
        .map(|k| {
            let w = if k < 4 { &want_a } else { &want_b };
            w.iter().filter(|(s, v)| *s / PASS == k && v.status == decision::ACCEPTED).count()
        })
        .collect();
    eprintln!("closures per pass of {PASS} frames: {per_pass:?}, {} links", links.len());
    assert!(per_pass[4] as u64 >= PASS / 2, "the fifth pass closes: {per_pass:?}");
}

/// Corridor as a ROS 2 bag (its JPEGs as a CompressedImage topic, 0.1 s apart) whose query run
/// lost about a tenth of its frames (seeded), each kept frame stamped as the camera took it:
/// the mapper, with `frame_gaps = "stamps"`, finds the gaps in the stored stamps and its live
/// decisions are those of the offline matcher told each frame's gap.
#[test]
fn a_bag_that_lost_frames_gets_the_decisions_of_the_matcher_told_its_gaps() {
    let writer =
        std::process::Command::new("python3").args(["-c", "import mcap_ros2.writer"]).output();
    if !writer.is_ok_and(|o| o.status.success()) {
        dejavu_dataset::test_support::missing(
            "python3 with the mcap and mcap-ros2-support packages (pip install mcap mcap-ros2-support)",
        );
        return;
    }
    let root = dejavu_tests::repo_root();
    let mut images = Vec::new();
    for d in ["ref", "query"] {
        let dir = root.join("data/corridor").join(d);
        images.extend(dejavu_dataset::list_images(&dir).expect("the image folder lists"));
    }
    let mut x = 11u64;
    let kept: Vec<usize> = (0..images.len())
        .filter(|&i| {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            i < 111 || !(x >> 33).is_multiple_of(10)
        })
        .collect();
    let dir = tempfile::tempdir().expect("a temporary folder");
    let jpeg = dir.path().join("jpeg");
    std::fs::create_dir(&jpeg).expect("the folder is created");
    for &i in &kept {
        std::fs::copy(&images[i], jpeg.join(format!("{i:05}.jpg"))).expect("the image is copied");
    }
    let bag = dir.path().join("lost.mcap");
    let out = std::process::Command::new("python3")
        .arg(root.join("scripts/write-ros2-bag.py"))
        .arg(&bag)
        .args(["--index-from-name", "--compressed", "/camera/image_raw/compressed"])
        .arg(&jpeg)
        .output()
        .expect("python3 starts");
    assert!(out.status.success(), "write-ros2-bag.py: {}", String::from_utf8_lossy(&out.stderr));
    let p = TestPipeline::with_mapper(
        "seq-gaps",
        "",
        &format!("exclude_window = {WINDOW}\nkeyframes = \"off\"\nframe_gaps = \"stamps\"\n"),
    );
    p.replace_corridor_folders(&format!(
        "mcap = \"{}\"\ntopic = \"/camera/image_raw/compressed\"",
        bag.display()
    ));
    let client = connect(&p);
    let run = follow(&client, &mut p.up_command(), |_| {}).seen;
    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    assert_eq!(map.len(), kept.len(), "every message stored ({report})");
    let lost = images.len() - kept.len();
    assert!((8..=20).contains(&lost), "{lost} of the query run's 111 frames lost");
    let elapsed: Vec<u32> =
        std::iter::once(1).chain(kept.windows(2).map(|w| (w[1] - w[0]) as u32)).collect();
    let (want, _) = unbroken_told(&p, &map, &elapsed);
    let accepted = want.values().filter(|v| v.status == decision::ACCEPTED).count();
    assert!(accepted >= 40, "the query run closes loops: {accepted} accepted offline");
    assert_same(&by_seq(&run.decisions), &want, "live, told the gaps by the stamps");
    // and they are the gaps' decisions, not every frame counted as one
    let (plain, _) = unbroken(&p, &map);
    let counted = plain.values().filter(|v| v.status == decision::ACCEPTED).count();
    eprintln!("{accepted} closures told the gaps, {counted} counting every frame as one");
    assert_ne!(plain, want, "the gaps change decisions");
    // `dejavu map info` counts the frames the stored stamps say were lost
    let info = std::process::Command::new(dejavu_tests::bin_dir().join("dejavu"))
        .args(["map", "info"])
        .arg(&p.map_file)
        .output()
        .expect("dejavu map info runs");
    let text = String::from_utf8_lossy(&info.stdout);
    let row: Vec<&str> = text
        .lines()
        .find(|l| l.split_whitespace().nth(3) == Some(&kept.len().to_string()))
        .map(|l| l.split_whitespace().collect())
        .unwrap_or_default();
    assert_eq!(row.get(5..8), Some(&["100.0", "ms", &lost.to_string()][..]), "{text}");
    // and so does `dejavu bag info --stamps`, from the bag's header stamps
    let info = std::process::Command::new(dejavu_tests::bin_dir().join("dejavu"))
        .args(["bag", "info", "--stamps"])
        .arg(&bag)
        .output()
        .expect("dejavu bag info runs");
    let text = String::from_utf8_lossy(&info.stdout);
    let topic = text.lines().find(|l| l.starts_with("/camera/image_raw/compressed "));
    let fields: Vec<&str> = topic.map(|l| l.split_whitespace().collect()).unwrap_or_default();
    let (n, lost_text) = (kept.len().to_string(), lost.to_string());
    assert_eq!(fields.get(2..), Some(&[n.as_str(), "100.0", "ms", &lost_text][..]), "{text}");
    drop(client);
}

#[test]
fn bad_sequence_settings_are_refused_naming_the_key() {
    for (mapper, key) in [
        ("[mapper.sequence]\nlength = 0\n", "mapper.sequence.length"),
        ("[mapper.sequence]\nmin_confidence = 2.0\n", "mapper.sequence.min_confidence"),
        ("[mapper.sequence]\nmax_velocity = 99\n", "mapper.sequence.max_velocity"),
        ("[mapper.sequence]\nlenght = 10\n", "lenght"),
        ("matcher = \"single\"\n", "mapper.threshold"),
        ("matcher = \"seqslam\"\n", "seqslam"),
        ("replay_frames = 0\n", "mapper.replay_frames"),
    ] {
        let p = TestPipeline::with_mapper("seq-bad", "", &format!("exclude_window = 30\n{mapper}"));
        let (status, stderr) = p.up_to_end();
        assert!(!status.success(), "{key}: dejavu up refused the config");
        assert!(stderr.contains(key), "{key}: named in the error:\n{stderr}");
    }
}
