//! Keyframes in the live system, real processes end to end (docs/algorithms/keyframes.md): a
//! folder whose images repeat (a robot standing still) stores each place once, while every
//! frame is acknowledged (stored, or `ACK_NOT_STORED`) and loop-tested; a mapper killed with
//! SIGKILL during a stationary stretch stores each keyframe exactly once and acknowledges every
//! frame.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::{Duration, Instant};

use dejavu_client::{Client, LoopClosure, Options};
use dejavu_protocol::{ACK_DUPLICATE, ACK_NOT_STORED, MapAck};
use dejavu_tests::process::Running;
use dejavu_tests::{TestPipeline, copy_corridor, signal};

/// A folder of the bundled Corridor images where image `order[i]` is frame `i`.
fn folder(p: &TestPipeline, order: &[usize]) -> std::path::PathBuf {
    let n = order.iter().max().map_or(0, |m| m + 1);
    let originals = copy_corridor(&p.dir.path().join("originals"), n, |_, b| b);
    let dst = p.dir.path().join("frames");
    std::fs::create_dir_all(&dst).expect("create the frames folder");
    for (i, &o) in order.iter().enumerate() {
        let from = originals.join(format!("{o:05}.jpg"));
        std::fs::copy(&from, dst.join(format!("{i:05}.jpg"))).expect("copy a frame");
    }
    dst
}

fn pipeline(name: &str, order: &[usize], extra_source: &str) -> TestPipeline {
    let p = TestPipeline::with_mapper(name, extra_source, "exclude_window = 10\n");
    let dir = folder(&p, order);
    p.replace_corridor_folders(&format!("folders = [\"{}\"]", dir.display()));
    p
}

fn connect(p: &TestPipeline) -> Client {
    let cfg = p.load_config();
    let opts = Options { candidates: true, ..Options::ALL };
    Client::connect_with(&cfg.endpoint(), &format!("{}-test-client", p.prefix), opts)
        .expect("the client connects")
}

/// What a run showed a client: its acks and decisions, and `dejavu up`'s output.
struct Seen {
    acks: Vec<MapAck>,
    decisions: Vec<LoopClosure>,
    stdout: String,
    stderr: String,
    /// The highest seq acknowledged when the mapper was killed.
    killed_after: Option<u64>,
}

/// Runs `p` to its end; once `kill_at` frames are acknowledged, kills the mapper with SIGKILL.
fn run(p: &TestPipeline, kill_at: Option<usize>) -> Seen {
    let client = connect(p);
    let mut up = Running::start(p);
    let (mut acks, mut decisions) = (Vec::new(), Vec::new());
    let mut killed = false;
    let mut killed_after = None;
    let t = Instant::now();
    let status = loop {
        let _ = client.wait(Duration::from_millis(100));
        let new = client.acks().unwrap_or_default();
        acks.extend(new.into_iter().filter(|a| !a.is_control() && !a.is_end_of_stream()));
        decisions.extend(client.closures().unwrap_or_default());
        decisions.extend(client.candidates().unwrap_or_default());
        if let Some(at) = kill_at.filter(|&at| !killed && acks.len() >= at) {
            signal(up.service("dejavu-mapper"), libc::SIGKILL);
            killed = true;
            killed_after = acks.iter().map(|a| a.seq).max();
            eprintln!("mapper killed after {} acks (wanted {at})", acks.len());
        }
        if let Some(st) = up.exited() {
            break st;
        }
        if t.elapsed() > Duration::from_secs(400) {
            up.give_up("dejavu up did not finish");
        }
    };
    std::thread::sleep(Duration::from_millis(200));
    acks.extend(client.acks().unwrap_or_default().into_iter().filter(|a| !a.is_control()));
    decisions.extend(client.closures().unwrap_or_default());
    decisions.extend(client.candidates().unwrap_or_default());
    let (stdout, stderr) = (up.stdout(), up.stderr());
    assert!(status.success(), "dejavu up failed: {status}\n{stdout}\n{stderr}");
    assert!(kill_at.is_none() || killed, "ended before the kill\n{stderr}");
    Seen { acks, decisions, stdout, stderr, killed_after }
}

fn map_seqs(path: &Path) -> Vec<u64> {
    let (map, _) = dejavu_index::MapFile::load(path).expect("the map file loads");
    map.records().map(|r| r.seq).collect()
}

/// Per seq: acknowledged as stored (first time), as not stored, and as duplicates.
fn tally(acks: &[MapAck]) -> (Vec<u64>, BTreeSet<u64>, BTreeSet<u64>) {
    let (mut stored, mut not_stored, mut any) = (Vec::new(), BTreeSet::new(), BTreeSet::new());
    for a in acks.iter().filter(|a| !a.is_end_of_stream()) {
        any.insert(a.seq);
        if a.flags & ACK_NOT_STORED != 0 {
            not_stored.insert(a.seq);
        } else if a.flags & ACK_DUPLICATE == 0 {
            stored.push(a.seq);
        }
    }
    (stored, not_stored, any)
}

#[test]
fn repeated_frames_are_stored_once_and_every_frame_is_acknowledged_and_loop_tested() {
    // 30 places, each seen 4 times in a row (the robot stops at every place): 120 frames
    let (places, repeats) = (30usize, 4usize);
    let order: Vec<usize> = (0..places).flat_map(|i| std::iter::repeat_n(i, repeats)).collect();
    let p = pipeline("kf-repeat", &order, "");
    let seen = run(&p, None);
    let frames = order.len() as u64;
    let want: Vec<u64> = (0..places as u64).map(|i| i * repeats as u64).collect();
    assert_eq!(map_seqs(&p.map_file), want, "the first frame at each place is stored, only it");
    let (stored, not_stored, any) = tally(&seen.acks);
    assert_eq!(stored, want, "acknowledged as stored: the keyframes, once each");
    let others: BTreeSet<u64> = (0..frames).filter(|s| !want.contains(s)).collect();
    assert_eq!(not_stored, others, "every other frame is acknowledged as not stored");
    assert_eq!(any, (0..frames).collect(), "every frame acknowledged");
    let mut decided: BTreeMap<u64, usize> = BTreeMap::new();
    for d in &seen.decisions {
        *decided.entry(d.query_seq).or_default() += 1;
    }
    let tested: Vec<u64> = decided.keys().copied().collect();
    assert_eq!(tested, (0..frames).collect::<Vec<_>>(), "every frame is loop-tested");
    assert!(decided.values().all(|&n| n == 1), "one decision per frame: {decided:?}");
    let summary = format!("not stored: {}", others.len());
    assert!(seen.stdout.contains(&summary), "the summary counts them:\n{}", seen.stdout);
    assert!(seen.stdout.contains(&format!("frames in map: {places}")), "{}", seen.stdout);
    eprintln!("{}", seen.stderr.lines().rev().take(3).collect::<Vec<_>>().join("\n"));
}

#[test]
fn a_mapper_killed_while_the_robot_stands_still_stores_each_keyframe_once() {
    // 20 places, a stop of 60 frames at the last of them, 20 more places: 100 frames, 40 places
    let mut order: Vec<usize> = (0..20).collect();
    order.extend(std::iter::repeat_n(19, 60));
    order.extend(20..40);
    let p = pipeline("kf-kill", &order, "");
    let seen = run(&p, Some(35));
    let at = seen.killed_after;
    assert!(at.is_some_and(|s| (20..70).contains(&s)), "killed during the stop: after seq {at:?}");
    let want: Vec<u64> = (0..20).chain(80..100).collect();
    assert_eq!(
        map_seqs(&p.map_file),
        want,
        "every keyframe stored once, no frame of the stop\n{}",
        seen.stderr
    );
    let (stored, not_stored, any) = tally(&seen.acks);
    let unique: BTreeSet<u64> = stored.iter().copied().collect();
    assert_eq!(unique.len(), stored.len(), "a seq acknowledged as stored twice: {stored:?}");
    assert!(unique.iter().all(|s| want.contains(s)), "only keyframes acknowledged as stored");
    assert!(not_stored.iter().all(|s| (20..80).contains(s)), "{not_stored:?}");
    assert_eq!(any, (0..100).collect(), "no frame left unacknowledged");
    // decisions are published at least once: a frame acknowledged before the kill and not yet
    // tested is sent again (after the map's end) or replayed from the descriptors' history
    let tested: BTreeSet<u64> = seen.decisions.iter().map(|d| d.query_seq).collect();
    assert_eq!(tested, (0..100).collect(), "every frame loop-tested\n{}", seen.stderr);
}
