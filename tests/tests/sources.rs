//! Real sensor sources through `dejavu up`: a ROS 2 bag written by an independent writer
//! (PyPI `mcap` + `mcap-ros2-support`, scripts/write-ros2-bag.py) holding Corridor as an Image
//! (rgb8 and bgr8) and a CompressedImage (jpeg) topic gives the folder source's closures, with
//! the messages' header stamps on them; `dejavu bag info` lists the topics (with `--stamps`, each
//! topic's stamp period and the frames its stamps say were lost); a missing topic, an
//! unsupported encoding and a truncated bag fail naming file, topic and problem. GStreamer
//! (dejavu-ingest built with `--features gstreamer`, which these tests build into the binaries'
//! folder when the GStreamer development packages are there): a videotestsrc pipeline, a live one
//! with `live_policy = "latest"`, Corridor encoded into Matroska by gst-launch-1.0 (jpegenc
//! quality=100) giving the folder source's closures within a stated tolerance, the same file's
//! ingest stopped alone with SIGTERM mid-file and restarted without a frame lost or stored
//! twice, and a broken pipeline refused with the element's error.
//!
//! Python with mcap, or the GStreamer packages, missing: the test fails under
//! DEJAVU_REQUIRE_DATA=1 (CI installs them) and says what it skipped otherwise.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use dejavu_client::{Client, LoopClosure};
use dejavu_tests::{TestPipeline, bin_dir, repo_root};

const THRESHOLD: f32 = 0.68;
const EXCLUDE: u64 = 30;
/// The bag's first header stamp and the period between frames (the writer's defaults).
const STAMP0_NS: u64 = 1_700_000_000_000_000_000;
const PERIOD_NS: u64 = 100_000_000;

/// True (the test returns) when `what` is missing and DEJAVU_REQUIRE_DATA is not 1 (then it
/// fails naming `what`).
fn missing(what: &str) -> bool {
    dejavu_dataset::test_support::missing(what);
    true
}

/// The Corridor frames in folder-source order (reference, then query).
fn corridor() -> Vec<PathBuf> {
    let mut v = Vec::new();
    for d in ["ref", "query"] {
        let dir = repo_root().join("data/corridor").join(d);
        v.extend(dejavu_dataset::list_images(&dir).expect("the image folder lists"));
    }
    assert_eq!(v.len(), 222, "Corridor has 111 + 111 frames");
    v
}

/// What a run delivered.
struct Run {
    closures: Vec<LoopClosure>,
    acked: usize,
    stderr: String,
}

/// Runs `dejavu up` to its end, collecting closures and acks; panics when it fails.
fn run(p: &TestPipeline) -> Run {
    let cfg = p.load_config();
    let client = Client::connect(&cfg.endpoint(), &format!("{}-client", p.prefix))
        .expect("the client connects");
    let mut up = p.up();
    let err = up.stderr.take().map(|mut e| {
        std::thread::spawn(move || {
            let mut s = String::new();
            let _ = e.read_to_string(&mut s);
            s
        })
    });
    // seqs acknowledged as stored (not end of stream, duplicate, gap or reset acks)
    let skip =
        dejavu_protocol::ACK_DUPLICATE | dejavu_protocol::ACK_GAP | dejavu_protocol::ACK_RESET;
    let mut stored = std::collections::BTreeSet::new();
    let mut take = |acks: Vec<dejavu_protocol::MapAck>| {
        stored.extend(
            acks.iter().filter(|a| !a.is_end_of_stream() && a.flags & skip == 0).map(|a| a.seq),
        );
    };
    let (mut closures, t) = (Vec::new(), Instant::now());
    let status = loop {
        let _ = client.wait(Duration::from_millis(200));
        closures.extend(client.closures().unwrap_or_default());
        take(client.acks().unwrap_or_default());
        if let Ok(Some(st)) = up.try_wait() {
            closures.extend(client.closures().unwrap_or_default());
            take(client.acks().unwrap_or_default());
            break st;
        }
        assert!(t.elapsed() < Duration::from_secs(900), "dejavu up did not finish in 900 s");
    };
    let acked = stored.len();
    let stderr = err.and_then(|h| h.join().ok()).unwrap_or_default();
    assert!(status.success(), "dejavu up failed: {status}\n{stderr}");
    Run { closures, acked, stderr }
}

/// A pipeline over Corridor whose `[source]` images are replaced by `source` lines.
fn pipeline(name: &str, source: &str) -> TestPipeline {
    let p = TestPipeline::new(name, "", THRESHOLD, EXCLUDE);
    let text = std::fs::read_to_string(&p.config).expect("the test config reads");
    let text: Vec<String> = text
        .lines()
        .map(|l| if l.starts_with("folders = ") { source.to_owned() } else { l.to_owned() })
        .collect();
    std::fs::write(&p.config, text.join("\n")).expect("the test config is written");
    p
}

fn pairs(c: &[LoopClosure]) -> Vec<(u64, u64)> {
    c.iter().map(|c| (c.query_seq, c.match_seq)).collect()
}

/// The folder source's closures (one run, shared by the tests).
fn folder_closures() -> &'static [LoopClosure] {
    static ONCE: OnceLock<Vec<LoopClosure>> = OnceLock::new();
    ONCE.get_or_init(|| {
        ingest_binary();
        let p = TestPipeline::new("src-folder", "", THRESHOLD, EXCLUDE);
        let r = run(&p);
        assert_eq!(r.acked, 222, "every folder frame stored");
        assert!(!r.closures.is_empty(), "Corridor closes loops at this threshold");
        r.closures
    })
}

fn tool_ok(cmd: &mut Command) -> bool {
    cmd.output().is_ok_and(|o| o.status.success())
}

/// The bag: Corridor as `/camera/image_raw` (rgb8), `/camera/bgr` (bgr8) and
/// `/camera/image_raw/compressed` (the JPEG files), written by the Python writer. `None`: the
/// writer is missing (and not required).
fn corridor_bag() -> Option<&'static Path> {
    static ONCE: OnceLock<Option<(tempfile::TempDir, PathBuf)>> = OnceLock::new();
    ONCE.get_or_init(|| {
        let py = tool_ok(Command::new("python3").args(["-c", "import mcap_ros2.writer"]));
        if !py && missing("python3 with the mcap and mcap-ros2-support packages (pip install mcap mcap-ros2-support)") {
            return None;
        }
        let dir = tempfile::tempdir().expect("a temporary folder");
        // raw frames: the JPEGs decoded by the decoder the folder source uses, as PPM
        let (raw, jpeg) = (dir.path().join("raw"), dir.path().join("jpeg"));
        for d in [&raw, &jpeg] {
            std::fs::create_dir(d).expect("the folder is created");
        }
        for (i, f) in corridor().iter().enumerate() {
            let img = dejavu_image::load_rgb(f).expect("the image decodes");
            let mut ppm = format!("P6\n{} {}\n255\n", img.width(), img.height()).into_bytes();
            ppm.extend_from_slice(img.as_raw());
            std::fs::write(raw.join(format!("{i:05}.ppm")), ppm).expect("the PPM is written");
            std::fs::copy(f, jpeg.join(format!("{i:05}.jpg"))).expect("the image is copied");
        }
        let bag = dir.path().join("corridor.mcap");
        let out = Command::new("python3")
            .arg(repo_root().join("scripts/write-ros2-bag.py"))
            .arg(&bag)
            .args(["--raw", "/camera/image_raw", "rgb8"])
            .arg(&raw)
            .args(["--raw", "/camera/bgr", "bgr8"])
            .arg(&raw)
            .args(["--compressed", "/camera/image_raw/compressed"])
            .arg(&jpeg)
            .output()
            .expect("python3 starts");
        assert!(out.status.success(), "write-ros2-bag.py: {}", String::from_utf8_lossy(&out.stderr));
        Some((dir, bag))
    })
    .as_ref()
    .map(|(_, b)| b.as_path())
}

/// A bag topic through `dejavu up` gives the folder source's closures, stamped with the
/// messages' header stamps.
fn bag_topic_matches_the_folder_source(name: &str, topic: &str) {
    let Some(bag) = corridor_bag() else { return };
    ingest_binary();
    let p = pipeline(name, &format!("mcap = \"{}\"\ntopic = \"{topic}\"", bag.display()));
    let r = run(&p);
    assert_eq!(r.acked, 222, "{topic}: every message stored");
    let want = folder_closures();
    assert_eq!(pairs(&r.closures), pairs(want), "{topic}: the folder source's closures");
    for (c, w) in r.closures.iter().zip(want) {
        assert!((c.distance - w.distance).abs() <= 1e-5, "{topic} seq {}: distance", c.query_seq);
        assert_eq!(c.query_stamp_ns, STAMP0_NS + c.query_seq * PERIOD_NS, "header stamp");
        assert_eq!(c.match_stamp_ns, STAMP0_NS + c.match_seq * PERIOD_NS, "header stamp");
    }
}

#[test]
fn bag_image_topic_gives_the_folder_closures() {
    bag_topic_matches_the_folder_source("src-bag-rgb", "/camera/image_raw");
}

#[test]
fn bag_bgr8_image_topic_gives_the_folder_closures() {
    bag_topic_matches_the_folder_source("src-bag-bgr", "/camera/bgr");
}

#[test]
fn bag_compressed_topic_gives_the_folder_closures() {
    bag_topic_matches_the_folder_source("src-bag-jpeg", "/camera/image_raw/compressed");
}

fn dejavu(args: &[&str]) -> (bool, String, String) {
    let o = Command::new(bin_dir().join("dejavu")).args(args).output().expect("dejavu runs");
    let s = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    (o.status.success(), s(&o.stdout), s(&o.stderr))
}

#[test]
fn bag_info_lists_the_image_topics_with_counts() {
    let Some(bag) = corridor_bag() else { return };
    let (ok, out, err) = dejavu(&["bag", "info", &bag.to_string_lossy()]);
    assert!(ok, "{err}");
    for (topic, ty) in [
        ("/camera/image_raw", "sensor_msgs/msg/Image"),
        ("/camera/bgr", "sensor_msgs/msg/Image"),
        ("/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage"),
    ] {
        let line = out.lines().find(|l| l.split_whitespace().next() == Some(topic));
        let fields: Vec<&str> = line.map(|l| l.split_whitespace().collect()).unwrap_or_default();
        assert_eq!(fields, [topic, ty, "222"], "{topic} in:\n{out}");
    }
    assert!(out.contains("3 image topics"), "{out}");
    // --stamps: every frame 0.1 s after the last, none lost
    let (ok, out, err) = dejavu(&["bag", "info", "--stamps", &bag.to_string_lossy()]);
    assert!(ok, "{err}");
    let line = out.lines().find(|l| l.starts_with("/camera/image_raw/compressed "));
    let fields: Vec<&str> = line.map(|l| l.split_whitespace().collect()).unwrap_or_default();
    assert_eq!(fields.get(2..), Some(&["222", "100.0", "ms", "0"][..]), "{out}");
}

/// `dejavu up` over `source` fails; its stderr.
fn refused(name: &str, source: &str) -> String {
    let p = pipeline(name, source);
    let (st, err) = p.up_to_end();
    assert!(!st.success(), "dejavu up over {source} should fail:\n{err}");
    err
}

#[test]
fn bag_errors_name_the_file_topic_and_problem() {
    let Some(bag) = corridor_bag() else { return };
    ingest_binary();
    let b = bag.display().to_string();
    let err = refused("src-bag-notopic", &format!("mcap = \"{b}\"\ntopic = \"/nope\""));
    assert!(
        err.contains(&b) && err.contains("no topic /nope") && err.contains("/camera/bgr"),
        "missing topic names the file, the topic and the image topics:\n{err}"
    );
    // a recording cut short: the first half of the file
    let dir = tempfile::tempdir().expect("a temporary folder");
    let cut = dir.path().join("cut.mcap");
    let bytes = std::fs::read(bag).expect("the bag reads");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).expect("the cut bag is written");
    let c = cut.display().to_string();
    let err = refused("src-bag-cut", &format!("mcap = \"{c}\"\ntopic = \"/camera/image_raw\""));
    assert!(err.contains(&c) && err.contains("truncated"), "truncated bag:\n{err}");
    let (ok, _, err) = dejavu(&["bag", "info", &c]);
    assert!(!ok && err.contains(&c) && err.contains("truncated"), "bag info, truncated:\n{err}");
    // an encoding dejavu does not read (written by the same writer)
    let ppm = dir.path().join("ppm");
    std::fs::create_dir(&ppm).expect("the folder is created");
    std::fs::write(ppm.join("0.ppm"), b"P6\n2 1\n255\n\x01\x02\x03\x04\x05\x06")
        .expect("the PPM is written");
    let odd = dir.path().join("odd.mcap");
    let out = Command::new("python3")
        .arg(repo_root().join("scripts/write-ros2-bag.py"))
        .arg(&odd)
        .args(["--raw", "/depth", "16UC1"])
        .arg(&ppm)
        .output()
        .expect("python3 starts");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let o = odd.display().to_string();
    let err = refused("src-bag-enc", &format!("mcap = \"{o}\"\ntopic = \"/depth\""));
    assert!(
        err.contains(&o) && err.contains("/depth") && err.contains("encoding '16UC1'"),
        "unsupported encoding names file, topic and encoding:\n{err}"
    );
}

/// The binaries' folder holds a dejavu-ingest with the `gstreamer` feature: built here (cargo,
/// the same profile as the tests) when the GStreamer development packages are installed.
/// Every test of this file that runs a pipeline calls this first, so that the binary is not
/// replaced under a running one. False: GStreamer missing (and not required).
fn ingest_binary() -> bool {
    static ONCE: OnceLock<bool> = OnceLock::new();
    *ONCE.get_or_init(|| {
        if !tool_ok(Command::new("pkg-config").args([
            "--exists",
            "gstreamer-app-1.0",
            "gstreamer-video-1.0",
        ])) {
            return !missing("the GStreamer development packages (scripts/setup.sh installs them)");
        }
        if !tool_ok(Command::new("gst-inspect-1.0").args(["jpegdec"])) {
            return !missing("GStreamer's tools and plugins (gstreamer1.0-tools, -plugins-good)");
        }
        let dir = bin_dir();
        let target = dir.parent().map(Path::to_path_buf).unwrap_or_default();
        let mut cmd = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
        // `--workspace` with one binary selected: the features of the dependencies are resolved
        // for the whole workspace, as for `cargo build --workspace --bins`, so only ingest and
        // the GStreamer crates are compiled here (a `-p` build would resolve them for ingest
        // alone and compile most of its dependencies a second time).
        cmd.args(["build", "--workspace", "--bin", "dejavu-ingest"])
            .args(["--features", "dejavu-ingest/gstreamer"])
            .env("CARGO_TARGET_DIR", &target)
            .current_dir(repo_root());
        if dir.file_name().is_some_and(|n| n == "release") {
            cmd.arg("--release");
        }
        let out = cmd.output().expect("cargo runs");
        assert!(
            out.status.success(),
            "cargo build --workspace --bin dejavu-ingest --features dejavu-ingest/gstreamer:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        true
    })
}

#[test]
fn gstreamer_videotestsrc_frames_reach_the_map() {
    if !ingest_binary() {
        return;
    }
    let p = pipeline(
        "src-gst-test",
        "gstreamer = \"videotestsrc num-buffers=40 pattern=ball ! video/x-raw,width=320,height=240 ! videoconvert\"",
    );
    let r = run(&p);
    assert_eq!(r.acked, 40, "every buffer stored\n{}", r.stderr);
    assert!(r.stderr.contains("end of stream"), "{}", r.stderr);
}

/// `frames=N dropped=M` of ingest's "gstreamer done" line.
fn done_counts(stderr: &str) -> (u64, u64) {
    let plain: String = {
        // drop the log's colour codes (ESC [ ... m)
        let mut out = String::new();
        let mut esc = false;
        for c in stderr.chars() {
            match (esc, c) {
                (false, '\u{1b}') => esc = true,
                (true, 'm') => esc = false,
                (true, _) => {}
                (false, c) => out.push(c),
            }
        }
        out
    };
    let line = plain.lines().find(|l| l.contains("gstreamer done")).unwrap_or_default();
    let num = |key: &str| {
        line.split_whitespace()
            .find_map(|w| w.strip_prefix(key))
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no {key} in {line:?}"))
    };
    (num("frames="), num("dropped="))
}

#[test]
fn gstreamer_live_latest_drops_what_the_extractor_cannot_take_and_counts_it() {
    if !ingest_binary() {
        return;
    }
    // 640x480 at 30 fps, faster than the CNN on this machine: frames are replaced, not queued
    let p = pipeline(
        "src-gst-live",
        "gstreamer = \"videotestsrc is-live=true num-buffers=90 ! video/x-raw,width=640,height=480,framerate=30/1 ! videoconvert\"\nlive_policy = \"latest\"",
    );
    // every frame a place, so that the map's stamps show what was dropped
    let text = std::fs::read_to_string(&p.config).expect("the test config reads");
    let text = text.replacen("[mapper]\n", "[mapper]\nkeyframes = \"off\"\n", 1);
    std::fs::write(&p.config, text).expect("the test config is written");
    let r = run(&p);
    let (frames, dropped) = done_counts(&r.stderr);
    assert_eq!(r.acked as u64, frames, "every published frame stored\n{}", r.stderr);
    // the last buffer may be in the slot at end of stream, unpublished
    assert!((89..=90).contains(&(frames + dropped)), "{frames} + {dropped} of 90\n{}", r.stderr);
    // the buffers' presentation times are capture times: `dejavu map info` reads the frame
    // period from the stored stamps, and no frame missing that ingest did not drop (it counts
    // the drops in the stamps' gaps, but for those among a session's first frames, before its
    // period is known, and beyond 16 in a row)
    let (ok, out, err) = dejavu(&["map", "info", &p.map_file.to_string_lossy()]);
    assert!(ok, "{err}");
    let row = out.lines().find(|l| l.split_whitespace().nth(3) == Some(&frames.to_string()));
    let fields: Vec<&str> = row.map(|l| l.split_whitespace().collect()).unwrap_or_default();
    assert_eq!(fields.get(5..7), Some(&["33.3", "ms"][..]), "{out}");
    let missing: u64 = fields.get(7).and_then(|m| m.parse().ok()).unwrap_or(u64::MAX);
    eprintln!("ingest dropped {dropped}, the stamps miss {missing}");
    assert!(missing <= dropped, "{missing} missing, {dropped} dropped\n{out}");
}

#[test]
fn gstreamer_errors_name_the_pipeline_and_element() {
    if !ingest_binary() {
        return;
    }
    let err = refused("src-gst-bad", "gstreamer = \"nosuchelement ! videoconvert\"");
    assert!(
        err.contains("source.gstreamer") && err.contains("nosuchelement"),
        "an unknown element:\n{err}"
    );
    let err = refused(
        "src-gst-nofile",
        "gstreamer = \"filesrc location=/nonexistent/run.mkv ! decodebin ! videoconvert\"",
    );
    assert!(err.contains("source.gstreamer") && err.contains("filesrc"), "a missing file:\n{err}");
}

/// Corridor's JPEGs as one numbered sequence, re-encoded at quality 100 into a Matroska file
/// in `dir`; returns the `[source]` line that plays it.
fn mkv_source(dir: &Path) -> String {
    for (i, f) in corridor().iter().enumerate() {
        std::fs::copy(f, dir.join(format!("{i:05}.jpg"))).expect("the image is copied");
    }
    let mkv = dir.join("corridor.mkv");
    let out = Command::new("gst-launch-1.0")
        .arg("-q")
        .arg("multifilesrc")
        .arg(format!("location={}/%05d.jpg", dir.display()))
        .args(["index=0", "stop-index=221", "caps=image/jpeg,framerate=10/1", "!", "jpegdec"])
        .args(["!", "jpegenc", "quality=100", "!", "matroskamux", "!", "filesink"])
        .arg(format!("location={}", mkv.display()))
        .output()
        .expect("gst-launch-1.0 runs");
    assert!(out.status.success(), "gst-launch-1.0: {}", String::from_utf8_lossy(&out.stderr));
    format!(
        "gstreamer = \"filesrc location={} ! matroskademux ! jpegdec ! videoconvert\"",
        mkv.display()
    )
}

/// A GStreamer ingest stopped alone with SIGTERM mid-file exits `EXIT_STOPPED` (its work is
/// not done), is restarted, skips the frames the map holds and stores the rest: every frame of
/// the file once.
#[test]
fn a_terminated_gstreamer_ingest_is_restarted_and_loses_nothing() {
    if !ingest_binary() {
        return;
    }
    let dir = tempfile::tempdir().expect("a temporary folder");
    let p = pipeline("src-gst-term", &mkv_source(dir.path()));
    dejavu_tests::faults::signal_in(&p, "dejavu-ingest", 0, 60, libc::SIGTERM);
}

#[test]
fn gstreamer_video_file_gives_the_folder_closures() {
    if !ingest_binary() {
        return;
    }
    let dir = tempfile::tempdir().expect("a temporary folder");
    let p = pipeline("src-gst-mkv", &mkv_source(dir.path()));
    let r = run(&p);
    assert_eq!(r.acked, 222, "every frame of the file stored\n{}", r.stderr);
    let want = folder_closures();
    // The video is re-encoded (jpegenc quality=100, 4:2:0 chroma) and decoded by libjpeg and
    // videoconvert (YUV -> RGB), not by the image crate from the original files: pixels differ
    // by a few levels, descriptors by enough that near-threshold closures and near-equal
    // matches change. Measured on this machine: 26 of 110 closures differ. The tolerance: at
    // least three quarters of the folder source's closures found identically.
    let (got, w) = (pairs(&r.closures), pairs(want));
    let common = got.iter().filter(|g| w.contains(g)).count();
    assert!(
        common * 4 >= w.len() * 3,
        "{common} of {} folder closures found: {got:?} vs {w:?}",
        w.len()
    );
}
