//! Faults, with the real processes: each service killed with SIGKILL mid-run, with ingest paced
//! by credits (`fps = 0`) and at a camera's rate (`fps = 30`), and ingest and the extractor
//! stopped alone with SIGTERM (which they take for "restart me", not "done"): every seq of the
//! sequence is stored exactly once, none missing (the restarted service, the rewinding ingest
//! and the mapper's gap refusals between them), the mapper's also with the approximate index
//! (its graph rebuilt from the map file and saved whole at the end); what can never work is refused by the service
//! at start-up with `EXIT_PERMANENT`, naming the key (a layer the model lacks, more threads than
//! CPUs, `max_descriptor_dim` below the layer's size, a map folder that cannot be written, a
//! missing source); a truncated JPEG is a skipped frame; a second run over a map with another
//! folder is refused instead of storing nothing; a map file that stops taking writes (as a full
//! disk does) holds the pipeline without losing or duplicating a frame.

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use dejavu_client::Client;
use dejavu_protocol::{ACK_DUPLICATE, EXIT_PERMANENT};
use dejavu_tests::faults::{FRAMES, signal_in};
use dejavu_tests::process::{Held, Running, refusal};
use dejavu_tests::{TestPipeline, copy_corridor, repo_root, signal};

/// Runs the Corridor at `fps`, SIGKILLs `service` once 60 frames are acknowledged, and checks
/// that the map holds every seq exactly once when the run ends.
fn kill_mid_run(service: &str, fps: u32) {
    kill_after(service, fps, 60, "");
}

/// Runs the Corridor at `fps`, SIGKILLs `service` once `at` frames are acknowledged as stored,
/// and checks that `dejavu up` ends well with every seq in the map exactly once.
fn kill_after(service: &str, fps: u32, at: usize, tag: &str) {
    let p = TestPipeline::new(
        &format!("kill-{}-{fps}{tag}", &service[7..]),
        &format!("fps = {fps}"),
        0.68,
        30,
    );
    kill_in(&p, service, fps, at);
}

/// Runs pipeline `p` (Corridor's 222 frames at `fps`, from any source), SIGKILLs `service` once
/// `at` frames are acknowledged as stored, and checks that `dejavu up` ends well with every seq
/// in the map exactly once.
fn kill_in(p: &TestPipeline, service: &str, fps: u32, at: usize) {
    signal_in(p, service, fps, at, libc::SIGKILL);
}

#[test]
fn killed_ingest_loses_nothing_at_fps_0() {
    kill_mid_run("dejavu-ingest", 0);
}

#[test]
fn killed_ingest_loses_nothing_at_fps_30() {
    kill_mid_run("dejavu-ingest", 30);
}

/// SIGTERM to ingest or the extractor alone: the service stops cleanly but its work is not
/// done, so it exits `EXIT_STOPPED` (not 0, which would tell the supervisor it is finished and
/// leave the pipeline waiting) and is restarted like a crashed one.
fn terminate_mid_run(service: &str, fps: u32) {
    let p = TestPipeline::new(
        &format!("term-{}-{fps}", &service[7..]),
        &format!("fps = {fps}"),
        0.68,
        30,
    );
    signal_in(&p, service, fps, 60, libc::SIGTERM);
}

#[test]
fn a_terminated_ingest_is_restarted_and_loses_nothing() {
    terminate_mid_run("dejavu-ingest", 30);
}

#[test]
fn a_terminated_extractor_is_restarted_and_loses_nothing() {
    terminate_mid_run("dejavu-extractor", 0);
}

#[test]
fn killed_extractor_loses_nothing_at_fps_0() {
    kill_mid_run("dejavu-extractor", 0);
}

#[test]
fn killed_extractor_loses_nothing_at_fps_30() {
    kill_mid_run("dejavu-extractor", 30);
}

/// The mapper killed in the stream's last frames, after ingest sent its end of stream: the
/// restarted mapper is replayed the extractor's unacknowledged descriptors, that end of stream
/// among them, and acknowledges it, while ingest, rewound by the restart, sends the frames after
/// the map's end again and a new end of stream. The extractor must stay for those (it exits when
/// ingest is finished, not on the first acknowledged end): it once exited, and ingest waited
/// for credits and acks that never came until `dejavu up` was interrupted.
#[test]
fn a_mapper_killed_after_the_end_of_stream_was_sent_ends_the_run_with_every_frame() {
    kill_after("dejavu-mapper", 30, FRAMES as usize - 12, "-end");
}

/// At a rate the extractor cannot keep (its queue full when ingest reaches the end), the end of
/// stream waits for a place in the queue like a frame: it once went on top and overwrote the
/// oldest frame, which the mapper then refused a gap for and ingest sent again.
#[test]
fn the_end_of_stream_never_overwrites_a_frame() {
    let p = TestPipeline::new("eos-full", "fps = 100", 0.68, 30);
    let out = p.up().wait_with_output().expect("run dejavu up to its end");
    let (stdout, stderr) =
        (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "dejavu up failed: {}\n{stdout}\n{stderr}", out.status);
    assert!(
        stdout.contains("gap refusals: 0 "),
        "no frame lost on the way, not even one sent again:\n{stdout}\n{stderr}"
    );
    let (map, _) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let seqs: Vec<u64> = map.records().map(|r| r.seq).collect();
    assert_eq!(seqs, (0..FRAMES).collect::<Vec<u64>>());
}

#[test]
fn killed_mapper_loses_nothing_at_fps_0() {
    kill_mid_run("dejavu-mapper", 0);
}

#[test]
fn killed_mapper_loses_nothing_at_fps_30() {
    kill_mid_run("dejavu-mapper", 30);
}

/// The mapper with the approximate index (`mapper.index = "approximate"`: the HNSW graph of
/// 8-bit codes from the first place, over each place's first 4096 values) SIGKILLed mid-run: the restarted mapper rebuilds or
/// reloads its graph from the map file, every seq is stored once, and the end of the stream
/// leaves an index file that covers the whole map.
#[test]
fn a_killed_mapper_with_the_approximate_index_loses_nothing_and_saves_its_graph() {
    let p = TestPipeline::with_mapper(
        "kill-mapper-ann",
        "fps = 0",
        // (`[mapper.graph]` reaches the mapper's index)
        "exclude_window = 30\nmatcher = \"single\"\nthreshold = 0.68\nindex = \"approximate\"\n[mapper.graph]\nleading_values = 4096\n",
    );
    kill_in(&p, "dejavu-mapper", 0, 60);
    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let index = dejavu_index::index_path(&p.map_file);
    match dejavu_index::index_file_state(&map, report.created_unix_ns, &index) {
        dejavu_index::IndexFileState::Saved(info) => {
            assert_eq!((info.places, info.dim, info.graph_dim), (FRAMES, 50_176, 4096), "{info:?}");
            assert_eq!(info.precision, Some(dejavu_index::GraphPrecision::I8), "{info:?}");
            assert!(info.scale > 0.0, "{info:?}");
        }
        other => panic!("{}: {other:?}", index.display()),
    }
    // and `dejavu map info` says what the graph holds
    let out = Command::new(dejavu_tests::bin_dir().join("dejavu"))
        .args(["map", "info"])
        .arg(&p.map_file)
        .output()
        .expect("run dejavu map info");
    let info = String::from_utf8_lossy(&out.stdout);
    assert!(info.contains("4096-d (the first of 50176) 8-bit codes"), "{info}");
}

/// Sets the soft file-size limit (`RLIMIT_FSIZE`) of process `pid`.
fn set_file_size_limit(pid: i32, bytes: libc::rlim_t) {
    let mut old = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: prlimit on a live process of this user, with valid pointers.
    let rc = unsafe { libc::prlimit(pid, libc::RLIMIT_FSIZE, std::ptr::null(), &mut old) };
    assert_eq!(rc, 0, "prlimit read {pid}: {}", std::io::Error::last_os_error());
    let new = libc::rlimit { rlim_cur: bytes.min(old.rlim_max), rlim_max: old.rlim_max };
    // SAFETY: as above.
    let rc = unsafe { libc::prlimit(pid, libc::RLIMIT_FSIZE, &new, std::ptr::null_mut()) };
    assert_eq!(rc, 0, "prlimit set {pid}: {}", std::io::Error::last_os_error());
}

/// The map file stops taking the mapper's writes mid-run, as a full disk does: the running
/// mapper's file-size limit (`RLIMIT_FSIZE`, set from outside with prlimit(2)) is put at the
/// file's length, so every further write fails (`EFBIG`, where a full disk gives `ENOSPC`). The
/// mapper neither exits nor acknowledges the frame it could not write: it stays the same
/// process, answers a statistics query flagged `write_blocked` with the map as it was, and takes
/// nothing more. Once the limit is lifted it writes the held frame, and the run ends with every
/// seq stored exactly once. The writes are refused twice: in the reference run (the frame's
/// record refused), and inside the revisit (the sequence matcher closing query frames on the
/// reference), where the decisions of the frames stored before it link places (their links may
/// be what is refused first): every closure published has its link in the map file, and every
/// link its closure.
#[test]
fn a_mapper_whose_map_file_refuses_writes_holds_the_frame_and_goes_on_when_it_can() {
    let p = TestPipeline::with_mapper(
        "write-refused",
        "fps = 0",
        "exclude_window = 30\nmatcher = \"sequence\"\n",
    );
    let cfg = p.load_config();
    let client = Client::connect(&cfg.endpoint(), &format!("{}-test-client", p.prefix))
        .expect("connect a test client to the pipeline");
    let mut up = Running::start(&p);
    let mut stored = Vec::new();
    let mut closures = Vec::new();
    let mut blocks = Vec::new();
    let t = Instant::now();
    let status = loop {
        let _ = client.wait(Duration::from_millis(100));
        closures.extend(client.closures().unwrap_or_default());
        for a in client.acks().unwrap_or_default() {
            if !a.is_end_of_stream() && !a.is_control() && a.flags & ACK_DUPLICATE == 0 {
                stored.push(a.seq);
            }
        }
        if let Some(&at) = [60, 170].get(blocks.len())
            && stored.len() >= at
        {
            let pid = up.service("dejavu-mapper");
            let len = std::fs::metadata(&p.map_file).expect("map file").len();
            set_file_size_limit(pid, len);
            // refused writes: the mapper stays, holds the frame, serves, takes nothing more
            std::thread::sleep(Duration::from_secs(3));
            let first = client.stats(Duration::from_secs(5)).expect("stats while blocked");
            let acked = stored.len() + client.acks().unwrap_or_default().len();
            std::thread::sleep(Duration::from_secs(2));
            let second = client.stats(Duration::from_secs(5)).expect("stats while blocked");
            assert!(first.stats.write_blocked() && second.stats.write_blocked(), "{first:?}");
            assert_eq!(first.stats.frames, second.stats.frames, "nothing stored while blocked");
            assert!(client.acks().unwrap_or_default().is_empty(), "nothing acknowledged");
            assert_eq!(up.service("dejavu-mapper"), pid, "the same mapper process");
            set_file_size_limit(pid, libc::RLIM_INFINITY);
            blocks.push((pid, second.stats.frames, acked));
        }
        if let Some(st) = up.exited() {
            break st;
        }
        if t.elapsed() > Duration::from_secs(400) {
            up.give_up("write-refused: dejavu up did not finish");
        }
    };
    std::thread::sleep(Duration::from_millis(200));
    let err = up.stderr();
    assert!(status.success(), "dejavu up failed: {status}\n{err}");
    closures.extend(client.closures().unwrap_or_default());
    assert_eq!(blocks.len(), 2, "ended before 170 acks\n{err}");
    let refusals: Vec<&str> = err.lines().filter(|l| l.contains("could not be written")).collect();
    assert_eq!(refusals.len(), 2, "each block's refusal is logged once\n{err}");
    assert!(refusals[0].contains("it is held, not acknowledged"), "a record first\n{err}");
    let ends = err.lines().filter(|l| l.contains("writable again")).count();
    assert_eq!(ends, 2, "and each block's end\n{err}");
    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let seqs: Vec<u64> = map.records().map(|r| r.seq).collect();
    assert_eq!(
        seqs,
        (0..FRAMES).collect::<Vec<u64>>(),
        "mapper blocked twice ({blocks:?}: pid, places, acks): every seq once ({report})\n{err}"
    );
    let published: BTreeSet<(u64, u64)> =
        closures.iter().map(|c| (c.query_seq, c.match_seq)).collect();
    let linked: BTreeSet<(u64, u64)> = map.links().iter().map(|l| (l.seq, l.to)).collect();
    assert!(published.len() > 20, "the revisit closes: {} closures", published.len());
    assert_eq!(published, linked, "each closure published has its link, each link its closure");
    for line in err.lines().filter(|l| l.contains("written") || l.contains("writable")) {
        eprintln!("{line}");
    }
    drop(client);
}

/// A mapper started on a full disk with a new session (as every `dejavu up` begins one, named
/// by its start time): the session's entry is the first thing it writes, and the map file
/// refuses it (the mapper's file-size limit, set before it starts, at the file's length). The
/// mapper stays up on the map as it is, answers a statistics query flagged `write_blocked`, and
/// once the limit is lifted writes the entry: the map then holds the new session after the
/// old one, and the mapper stops cleanly on SIGTERM.
#[test]
fn a_mapper_started_on_a_full_disk_holds_its_new_session_until_it_can_write() {
    // a map of pool5 places, 20 MB: the limit at its length leaves room for the shared memory
    // the mapper's ports create (the limit is the whole process's)
    const DIM: usize = 50_176;
    const PLACES: u64 = 100;
    let p = TestPipeline::new("write-refused-start", "fps = 0", 0.68, 30);
    {
        let spec =
            dejavu_index::MapSpec { model: "squeezenet".into(), layer: "pool5".into(), dim: DIM };
        let policy = dejavu_index::FlushPolicy::EveryRecord;
        let (mut dm, _) = dejavu_index::DurableMap::open(&p.map_file, &spec, policy).expect("map");
        dm.start_session("test", 1).expect("the earlier run's session");
        for s in 0..PLACES {
            let mut d = vec![0.0f32; DIM];
            d[s as usize] = 1.0;
            dm.insert(s, s, &d).expect("insert");
        }
    }
    edit_config(&p, &[("session = \"test\"", "session = \"second\"")]);
    let len = std::fs::metadata(&p.map_file).expect("map file").len();
    let mut cmd = Command::new(dejavu_tests::bin_dir().join("dejavu-mapper"));
    cmd.arg("--config")
        .arg(&p.config)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    // SAFETY: between fork and exec the closure calls setrlimit only (async-signal-safe).
    unsafe {
        use std::os::unix::process::CommandExt;
        cmd.pre_exec(move || {
            let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
            if libc::getrlimit(libc::RLIMIT_FSIZE, &mut lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            lim.rlim_cur = len.min(lim.rlim_max);
            if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let mut mapper = Running::spawn(&mut cmd);
    let cfg = p.load_config();
    let client = Client::connect_queries(&cfg.endpoint(), &format!("{}-test-client", p.prefix))
        .expect("connect a test client to the pipeline");
    let stats = |client: &Client| client.stats(Duration::from_secs(2)).map(|r| r.stats);
    let t = Instant::now();
    let blocked = loop {
        if let Ok(s) = stats(&client) {
            break s;
        }
        if let Some(st) = mapper.exited() {
            panic!("the mapper exited ({st}) instead of holding\n{}", mapper.stderr());
        }
        assert!(t.elapsed() < Duration::from_secs(60), "no answer\n{}", mapper.stderr());
    };
    assert!(blocked.write_blocked(), "{blocked:?}\n{}", mapper.stderr());
    assert_eq!(blocked.frames, PLACES, "the map as it was");
    std::thread::sleep(Duration::from_secs(2));
    assert!(mapper.exited().is_none(), "still up\n{}", mapper.stderr());
    set_file_size_limit(mapper.pid(), libc::RLIM_INFINITY);
    mapper.wait_until("the session entry written", Duration::from_secs(30), |_| {
        stats(&client).is_ok_and(|s| !s.write_blocked())
    });
    signal(mapper.pid(), libc::SIGTERM);
    let status = mapper.wait(Duration::from_secs(30));
    let err = mapper.stderr();
    assert!(status.success(), "the mapper stops cleanly: {status}\n{err}");
    assert!(err.contains("the session entry could not be written"), "{err}");
    assert!(err.contains("writable again"), "{err}");
    let (map, _) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let names: Vec<&str> = map.sessions().iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["test", "second"], "the new session after the old one");
    assert_eq!(map.len(), PLACES as usize);
}

/// The test pipeline's config with `from` replaced by `to` (each must occur).
fn edit_config(p: &TestPipeline, edits: &[(&str, &str)]) {
    let mut text = std::fs::read_to_string(&p.config).expect("config");
    for (from, to) in edits {
        assert!(text.contains(from), "config has no '{from}'");
        text = text.replacen(from, to, 1);
    }
    std::fs::write(&p.config, text).expect("write config");
}

fn assert_permanent(service: &str, p: &TestPipeline, key: &str) {
    let (code, err) = refusal(service, &p.config);
    assert_eq!(code, Some(i32::from(EXIT_PERMANENT)), "{service}: permanent exit code\n{err}");
    assert!(err.contains(key), "{service}: the refusal names {key}:\n{err}");
}

#[test]
fn the_extractor_refuses_a_layer_the_model_lacks() {
    let p = TestPipeline::new("pool99", "", 0.68, 30);
    edit_config(
        &p,
        &[
            ("layers = [\"pool5\"]", "layers = [\"pool99\"]"),
            ("layer = \"pool5\"", "layer = \"pool99\""),
        ],
    );
    assert_permanent("dejavu-extractor", &p, "model.layers");
}

#[test]
fn the_extractor_refuses_more_threads_than_cpus() {
    let p = TestPipeline::new("threads", "", 0.68, 30);
    edit_config(&p, &[("backend = \"cpu\"", "backend = \"cpu\"\nthreads = 100000")]);
    assert_permanent("dejavu-extractor", &p, "model.threads");
}

#[test]
fn the_mapper_refuses_more_search_threads_than_cpus() {
    let p = TestPipeline::new("mthreads", "", 0.68, 30);
    edit_config(&p, &[("threshold = 0.68", "threshold = 0.68\nthreads = 100000")]);
    assert_permanent("dejavu-mapper", &p, "mapper.threads");
}

#[test]
fn the_extractor_refuses_a_descriptor_limit_below_the_layer() {
    let p = TestPipeline::new("maxdim", "\n[transport]\nmax_descriptor_dim = 100", 0.68, 30);
    assert_permanent("dejavu-extractor", &p, "transport.max_descriptor_dim");
}

#[test]
fn the_mapper_refuses_a_map_folder_it_cannot_write() {
    let p = TestPipeline::new("unwritable", "", 0.68, 30);
    // a regular file where the folder should be: not writable by anyone, root included
    let file = p.dir.path().join("plain-file");
    std::fs::write(&file, b"x").expect("write");
    let map = p.map_file.display().to_string();
    edit_config(&p, &[(&map, &format!("{}/map.djm", file.display()))]);
    assert_permanent("dejavu-mapper", &p, "mapper.map_file");
    // a read-only folder (meaningful only for a user the permissions bind: not root)
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        use std::os::unix::fs::PermissionsExt;
        let ro = p.dir.path().join("read-only");
        std::fs::create_dir(&ro).expect("mkdir");
        std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o555)).expect("chmod");
        edit_config(
            &p,
            &[(&format!("{}/map.djm", file.display()), &format!("{}/map.djm", ro.display()))],
        );
        assert_permanent("dejavu-mapper", &p, "mapper.map_file");
    }
}

#[test]
fn ingest_refuses_a_missing_source() {
    let p = TestPipeline::new("nosource", "", 0.68, 30);
    let r = repo_root().display().to_string();
    edit_config(
        &p,
        &[(&format!("\"{r}/data/corridor/query\""), &format!("\"{r}/data/corridor/nonesuch\""))],
    );
    assert_permanent("dejavu-ingest", &p, "source.folders");
}

#[test]
fn a_truncated_jpeg_is_a_skipped_frame() {
    let p = TestPipeline::new("truncated", "", 0.68, 30);
    // the first 12 Corridor images, the sixth truncated to 2 KB
    let folder = copy_corridor(&p.dir.path().join("frames"), 12, |i, mut bytes| {
        if i == 5 {
            bytes.truncate(2048);
        }
        bytes
    });
    p.replace_corridor_folders(&format!("folders = [\"{}\"]", folder.display()));
    let (st, err) = p.up_to_end();
    assert!(st.success(), "dejavu up: {st}\n{err}");
    assert!(err.contains("truncated JPEG"), "a warning names the cut file:\n{err}");
    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let seqs: Vec<u64> = map.records().map(|r| r.seq).collect();
    assert_eq!(seqs, vec![0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11], "seq 5 skipped, no other ({report})");
}

#[test]
fn a_second_run_with_another_folder_is_refused_not_dropped() {
    let p = TestPipeline::new("otherfolder", "max_frames = 20", 0.68, 30);
    let (st, err) = p.up_to_end();
    assert!(st.success(), "first run: {st}\n{err}");
    // the same map, the query traversal instead of the reference one
    let r = repo_root().display().to_string();
    edit_config(&p, &[(&format!("\"{r}/data/corridor/ref\", "), "")]);
    let (st, err) = p.up_to_end();
    assert!(!st.success(), "a second run with another folder must not pass silently:\n{err}");
    assert!(
        err.contains("not the traversal stored in the map") && err.contains("mapper.map_file"),
        "the refusal says why and names the option:\n{err}"
    );
    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    assert_eq!(map.records().count(), 20, "the first run's map is untouched ({report})");
}

/// Corridor's 222 JPEG files as the CompressedImage topic `/camera/image_raw/compressed` of a ROS
/// 2 bag written by the independent Python writer (scripts/write-ros2-bag.py), in `dir`. `None`:
/// Python with the mcap packages is missing (and DEJAVU_REQUIRE_DATA is not 1).
fn corridor_jpeg_bag(dir: &Path) -> Option<std::path::PathBuf> {
    let py = Command::new("python3")
        .args(["-c", "import mcap_ros2.writer"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !py {
        let what = "python3 with the mcap and mcap-ros2-support packages";
        if std::env::var("DEJAVU_REQUIRE_DATA").is_ok_and(|v| v == "1") {
            panic!("{what} (DEJAVU_REQUIRE_DATA=1: required)");
        }
        eprintln!("SKIPPED: {what}");
        return None;
    }
    let jpeg = copy_corridor(&dir.join("jpeg"), FRAMES as usize, |_, bytes| bytes);
    let bag = dir.join("corridor.mcap");
    let out = Command::new("python3")
        .arg(repo_root().join("scripts/write-ros2-bag.py"))
        .arg(&bag)
        .args(["--compressed", "/camera/image_raw/compressed"])
        .arg(&jpeg)
        .output()
        .expect("run python3 scripts/write-ros2-bag.py");
    assert!(out.status.success(), "write-ros2-bag.py: {}", String::from_utf8_lossy(&out.stderr));
    Some(bag)
}

/// The test pipeline reading Corridor from a bag instead of its folders.
fn bag_pipeline(name: &str, fps: u32) -> Option<TestPipeline> {
    let p = TestPipeline::new(name, &format!("fps = {fps}"), 0.68, 30);
    let bag = corridor_jpeg_bag(p.dir.path())?;
    p.replace_corridor_folders(&format!(
        "mcap = \"{}\"\ntopic = \"/camera/image_raw/compressed\"",
        bag.display()
    ));
    Some(p)
}

/// A bag source rewinds like a folder: ingest killed mid-run is restarted after the last
/// acknowledged message, and what was in flight is sent again, each seq stored once.
#[test]
fn killed_ingest_reading_a_bag_loses_nothing_at_fps_30() {
    let Some(p) = bag_pipeline("kill-bag-ingest-30", 30) else { return };
    kill_in(&p, "dejavu-ingest", 30, 60);
}

/// The same for a killed extractor (its reset rewinds the bag to the frame after the map's end).
#[test]
fn killed_extractor_reading_a_bag_loses_nothing_at_fps_0() {
    let Some(p) = bag_pipeline("kill-bag-extractor-0", 0) else { return };
    kill_in(&p, "dejavu-extractor", 0, 60);
}

/// The extractor killed once the mapper acknowledged the end of stream and before it heard that
/// ingest is finished: ingest then finishes with no extractor to tell, and the supervisor starts
/// a new one, which never gets a frame nor an end of stream. Ingest stays until an extractor
/// says it is leaving and tells the new one that it is finished (it used to exit, and the new
/// extractor waited forever). Made exact with SIGSTOP: the mapper is held near the end until the
/// extractor has forwarded the end of stream, then ingest is held while the mapper acknowledges
/// it, the extractor is killed and ingest goes on.
#[test]
fn an_extractor_killed_after_the_end_was_acknowledged_lets_the_run_finish() {
    let p = TestPipeline::new("kill-extractor-end", "fps = 0", 0.68, 30);
    let cfg = p.load_config();
    let client = Client::connect(&cfg.endpoint(), &format!("{}-test-client", p.prefix))
        .expect("connect a test client to the pipeline");
    let mut up = Running::start(&p);
    let forwarded = "end of stream forwarded";
    let mut stored = 0u64;
    let mut end_acked = false;
    let mut ingest: Option<Held> = None;
    let t = Instant::now();
    while !end_acked {
        let _ = client.wait(Duration::from_millis(50));
        for a in client.acks().unwrap_or_default() {
            if a.is_end_of_stream() {
                end_acked = true;
            } else if !a.is_control() && a.flags & ACK_DUPLICATE == 0 {
                stored += 1;
            }
        }
        if ingest.is_none() && stored >= FRAMES - 8 {
            // hold the mapper until the extractor has forwarded the end (ingest sent it)
            let mapper = Held::new(up.service("dejavu-mapper"));
            up.wait_until("the extractor forwards the end", Duration::from_secs(120), |up| {
                up.stderr().contains(forwarded)
            });
            // then hold ingest, so that it hears of the acknowledged end only after the kill
            ingest = Some(Held::new(up.service("dejavu-ingest")));
            mapper.release();
        }
        if up.exited().is_some() || t.elapsed() > Duration::from_secs(400) {
            up.give_up("the run ended (or hung) before the end of stream was acknowledged");
        }
    }
    let Some(ingest) = ingest else {
        up.give_up("the end was acknowledged before the mapper could be held")
    };
    signal(up.service("dejavu-extractor"), libc::SIGKILL);
    ingest.release();
    let status = up.wait(Duration::from_secs(180));
    let err = up.stderr();
    assert!(status.success(), "dejavu up failed: {status}\n{err}");
    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let seqs: Vec<u64> = map.records().map(|r| r.seq).collect();
    assert_eq!(seqs, (0..FRAMES).collect::<Vec<u64>>(), "every seq once, in order ({report})");
    drop(client);
}
