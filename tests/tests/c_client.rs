//! The C ABI (clients/c, `libdejavu`) against a live pipeline: `examples/watch.c`, built with the
//! system C compiler against `libdejavu.so`, and `examples/watch.cpp`, built as C++17 against
//! `libdejavu.a`, watch the run next to a Rust client and print the same closures; the seq query
//! each prints equals the map's own answer over the frames it held then; their statistics are the
//! Rust client's. The library's calls from Rust, in process: query by descriptor and the mapper's
//! refusals as status codes with the mapper's message.
//!
//! The libraries are the ones cargo built for this test (dejavu-c is a dependency of
//! dejavu-tests, so `target/<profile>/deps/libdejavu.{so,a}` are current). Without `cc` or `c++`
//! the test is skipped with a printed reason, and fails under `DEJAVU_REQUIRE_DATA=1` (CI).

use std::ffi::{CStr, CString, c_int};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use dejavu_client::{Client, LoopClosure, Options};
use dejavu_dataset::test_support::missing;
use dejavu_tests::{TestPipeline, bin_dir, repo_root, signal};

/// Closures each watcher prints before it queries and exits.
const CLOSURES: usize = 6;
/// The pipeline's exclusion window (the seq query leaves these frames out).
const EXCLUDE: u64 = 30;

fn has_compiler(cmd: &str) -> bool {
    Command::new(cmd).arg("--version").output().is_ok_and(|o| o.status.success())
}

/// Runs a compiler command line, panicking with its output on failure.
fn compile(cmd: &mut Command) {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The examples, compiled into `dir`: (watch.c on the cdylib, watch.cpp on the staticlib).
fn build_examples(dir: &Path) -> (PathBuf, PathBuf) {
    let deps = bin_dir().join("deps");
    let (so, a) = (deps.join("libdejavu.so"), deps.join("libdejavu.a"));
    for lib in [&so, &a] {
        assert!(lib.is_file(), "{} missing: cargo builds it with dejavu-tests", lib.display());
    }
    let c = repo_root().join("clients/c");
    let include = c.join("include");
    let warnings = ["-Wall", "-Wextra", "-Werror"];
    let watch_c = dir.join("watch_c");
    compile(
        Command::new("cc")
            .arg("-std=c11")
            .args(warnings)
            .arg("-I")
            .arg(&include)
            .arg(c.join("examples/watch.c"))
            .arg(format!("-L{}", deps.display()))
            .arg("-ldejavu")
            .arg(format!("-Wl,-rpath,{}", deps.display()))
            .arg("-o")
            .arg(&watch_c),
    );
    // the benchmark's receiver: compiled so that it cannot rot
    compile(
        Command::new("cc")
            .arg("-std=c11")
            .args(warnings)
            .arg("-I")
            .arg(&include)
            .arg(c.join("examples/count_closures.c"))
            .arg(&so)
            .arg("-o")
            .arg(dir.join("count_closures")),
    );
    let watch_cpp = dir.join("watch_cpp");
    compile(
        Command::new("c++")
            .arg("-std=c++17")
            .args(warnings)
            .arg("-I")
            .arg(&include)
            .arg(c.join("examples/watch.cpp"))
            .arg(&a)
            .args(["-lutil", "-lrt", "-lpthread", "-ldl"])
            .arg("-o")
            .arg(&watch_cpp),
    );
    (watch_c, watch_cpp)
}

/// A watcher process and its stdout lines as they come.
struct Watcher {
    name: &'static str,
    child: Child,
    lines: mpsc::Receiver<String>,
    seen: Vec<String>,
}

impl Watcher {
    fn start(name: &'static str, exe: &Path, config: &Path) -> Self {
        let mut child = Command::new(exe)
            .arg(config)
            .arg(CLOSURES.to_string())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("start {}: {e}", exe.display()));
        let (tx, lines) = mpsc::channel();
        let out = child.stdout.take().unwrap_or_else(|| panic!("{name}: no stdout"));
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        Self { name, child, lines, seen: Vec::new() }
    }

    /// Waits (up to `deadline`) for a line starting with `prefix`.
    fn wait_for(&mut self, prefix: &str, deadline: Duration) {
        let t = Instant::now();
        while !self.seen.iter().any(|l| l.starts_with(prefix)) {
            let left = deadline.saturating_sub(t.elapsed());
            match self.lines.recv_timeout(left) {
                Ok(l) => self.seen.push(l),
                Err(_) => {
                    let _ = self.child.kill();
                    panic!("{}: no '{prefix}' line within {deadline:?}: {:?}", self.name, self.seen)
                }
            }
        }
    }

    /// Waits (up to `deadline`) for the process to exit successfully; all its lines.
    fn finish(&mut self, deadline: Duration) -> Vec<String> {
        let t = Instant::now();
        loop {
            if let Some(st) = self.child.try_wait().expect("the child's status reads") {
                assert!(st.success(), "{} exited with {st}: {:?}", self.name, self.seen);
                break;
            }
            if t.elapsed() > deadline {
                let _ = self.child.kill();
                panic!("{} did not finish within {deadline:?}: {:?}", self.name, self.seen);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        // the reader thread ends at EOF
        while let Ok(l) = self.lines.recv_timeout(Duration::from_secs(10)) {
            self.seen.push(l);
        }
        self.seen.clone()
    }
}

/// A failing test leaves no watcher behind.
impl Drop for Watcher {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The line both examples print for a closure.
fn closure_line(c: &LoopClosure) -> String {
    format!(
        "closure {} -> {} distance {:.6} confidence {:.6} status {}",
        c.query_seq,
        c.match_seq,
        c.distance,
        c.confidence,
        c.status_name()
    )
}

/// What a watcher printed for its seq query: (seq, frames, last_seq, [(seq, distance)]).
fn parse_query(lines: &[String]) -> (u64, u64, u64, Vec<(u64, f32)>) {
    let q = lines
        .iter()
        .find(|l| l.starts_with("query "))
        .unwrap_or_else(|| panic!("no query line: {lines:?}"));
    // query S k 3: N matches (map frames F last_seq L)
    let w: Vec<&str> = q.split([' ', ':', '(', ')']).filter(|s| !s.is_empty()).collect();
    let num = |i: usize| -> u64 {
        w.get(i).and_then(|s| s.parse().ok()).unwrap_or_else(|| panic!("word {i} of '{q}'"))
    };
    let (seq, n, frames, last) = (num(1), num(4), num(8), num(10));
    let matches: Vec<(u64, f32)> = lines
        .iter()
        .filter_map(|l| l.strip_prefix("match "))
        .map(|m| {
            let v: Vec<&str> = m.split(' ').collect();
            match (v.first().and_then(|s| s.parse().ok()), v.get(2).and_then(|s| s.parse().ok())) {
                (Some(s), Some(d)) => (s, d),
                _ => panic!("bad match line '{m}'"),
            }
        })
        .collect();
    assert_eq!(matches.len() as u64, n, "{lines:?}");
    (seq, frames, last, matches)
}

#[test]
fn c_and_cpp_examples_see_what_the_rust_client_sees() {
    for cc in ["cc", "c++"] {
        if !has_compiler(cc) {
            return missing(&format!("the system compiler `{cc}`"));
        }
    }
    let p = TestPipeline::new("cabi", "loop = true", 0.68, EXCLUDE);
    let (watch_c, watch_cpp) = build_examples(p.dir.path());
    let cfg = p.load_config();
    let opts = Options { acks: false, ..Options::ALL };
    let client = Client::connect_with(&cfg.endpoint(), &format!("{}-rust", p.prefix), opts)
        .expect("the client connects");
    let mut c = Watcher::start("watch.c", &watch_c, &p.config);
    let mut cpp = Watcher::start("watch.cpp", &watch_cpp, &p.config);
    for w in [&mut c, &mut cpp] {
        w.wait_for("connected", Duration::from_secs(60));
    }

    // a never-ending source keeps the mapper answering after the closures
    let mut up = p.up();
    let mut closures = Vec::new();
    let t = Instant::now();
    while closures.len() < CLOSURES {
        let _ = client.wait(Duration::from_millis(200));
        closures.extend(client.closures().expect("the closures are received"));
        if let Ok(Some(st)) = up.try_wait() {
            panic!("dejavu up stopped early: {st}");
        }
        assert!(t.elapsed() < Duration::from_secs(600), "{} closures in 600 s", closures.len());
    }
    let want: Vec<String> = closures.iter().take(CLOSURES).map(closure_line).collect();
    let c_lines = c.finish(Duration::from_secs(120));
    let cpp_lines = cpp.finish(Duration::from_secs(120));
    let stats = client.stats(Duration::from_secs(5)).expect("the mapper answers stats");
    in_process_calls(&p, &client);
    signal(up.id() as i32, libc::SIGTERM);
    let st = up.wait().expect("the child is waited for");
    assert!(st.success(), "clean shutdown on SIGTERM: {st}");

    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    for (name, lines) in [("watch.c", &c_lines), ("watch.cpp", &cpp_lines)] {
        let got: Vec<&String> = lines.iter().filter(|l| l.starts_with("closure ")).collect();
        assert_eq!(got, want.iter().collect::<Vec<_>>(), "{name}: the Rust client's closures");
        let last = &closures[CLOSURES - 1];

        // the seq query: the map's own answer over the frames it held when it answered
        let (seq, frames, last_seq, matches) = parse_query(lines);
        assert_eq!(seq, last.query_seq, "{name} queries its last closure's frame");
        let spec = map.spec().clone();
        let mut then = dejavu_index::Map::with_precision(spec, map.precision())
            .expect("an empty map of the same spec");
        for r in map.records().filter(|r| r.seq <= last_seq) {
            then.append(r.seq, r.timestamp_ns, r.descriptor).expect("the record appends");
        }
        assert_eq!(then.len() as u64, frames, "{name}: frames in the answer's stats ({report})");
        let expect = then.knn_by_seq(seq, 3, EXCLUDE).expect("the exact k-NN answers");
        assert_eq!(matches.len(), expect.len(), "{name}: {matches:?} vs {expect:?}");
        for (&(s, d), e) in matches.iter().zip(&expect) {
            assert_eq!(s, e.seq, "{name}: {matches:?} vs {expect:?}");
            assert!((d - e.distance).abs() <= 2e-6, "{name}: seq {s} distance {d} vs {e:?}");
        }

        // statistics: the map's model, layer and dimension, and the stage latencies
        let s = lines
            .iter()
            .find(|l| l.starts_with("stats "))
            .unwrap_or_else(|| panic!("{name}: no stats line: {lines:?}"));
        let tail = format!(
            "dim {} model {} layer {}",
            stats.stats.dim,
            stats.stats.model.as_str(),
            stats.stats.layer.as_str()
        );
        assert!(s.ends_with(&tail), "{name}: '{s}' vs the Rust client's '{tail}'");
        let stages: Vec<&String> = lines.iter().filter(|l| l.starts_with("stage ")).collect();
        assert_eq!(stages.len(), stats.stages.len(), "{name}: {stages:?}");
        for (l, st) in stages.iter().zip(&stats.stages) {
            let stage = dejavu_telemetry::Stage::from_u32(st.stage).map(|s| s.name());
            let want = format!("stage {} count ", stage.unwrap_or("unknown"));
            assert!(l.starts_with(&want), "{name}: '{l}' vs '{want}'");
        }
    }
    drop(client);
    p.cleanup();
}

/// The library's text of the last failure on this thread.
fn last_error() -> String {
    // SAFETY: dejavu_last_error returns a NUL-terminated string owned by this thread.
    unsafe { CStr::from_ptr(dejavu::dejavu_last_error()) }.to_string_lossy().into_owned()
}

/// The C functions called from Rust while the pipeline runs: a queries-only handle, stats, a
/// query by a stored frame's descriptor, and the mapper's refusals.
fn in_process_calls(p: &TestPipeline, client: &Client) {
    let path = CString::new(p.config.as_os_str().as_encoded_bytes()).unwrap_or_default();
    let mut h = std::ptr::null_mut();
    // SAFETY: valid C string and out pointer.
    let rc = unsafe {
        dejavu::dejavu_connect(
            path.as_ptr(),
            c"c-abi-test".as_ptr(),
            dejavu::DEJAVU_CONNECT_QUERIES_ONLY,
            &mut h,
        )
    };
    assert_eq!(rc, dejavu::DEJAVU_OK, "{}", last_error());
    let mut closure = std::mem::MaybeUninit::<dejavu::DejavuClosure>::uninit();
    // SAFETY: live handle, writable out.
    let rc = unsafe { dejavu::dejavu_next_closure(h, closure.as_mut_ptr()) };
    assert_eq!(rc, dejavu::DEJAVU_ERR_NOT_SUBSCRIBED, "{}", last_error());

    let mut s = std::mem::MaybeUninit::<dejavu::DejavuMapStats>::uninit();
    // SAFETY: live handle, writable out.
    let rc = unsafe { dejavu::dejavu_stats(h, 5000, s.as_mut_ptr()) };
    assert_eq!(rc, dejavu::DEJAVU_OK, "{}", last_error());
    // SAFETY: dejavu_stats returned OK, so it wrote the struct.
    let s = unsafe { s.assume_init() };
    let rust = client.stats(Duration::from_secs(5)).expect("the mapper answers stats").stats;
    assert_eq!(s.dim, rust.dim);
    // SAFETY: the library's text fields are NUL-terminated.
    let layer = unsafe { CStr::from_ptr(s.layer.as_ptr()) };
    assert_eq!(layer.to_str().ok(), Some(rust.layer.as_str()));

    // a stored frame's descriptor finds that frame (or its copy of a later pass) at distance 0
    let (map, _) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let Some(rec) = map.records().nth(map.len() / 2) else { panic!("an empty map") };
    let mut m = [dejavu::DejavuMatch::default(); 3];
    let mut n = 0usize;
    let query = |d: &[f32], m: &mut [dejavu::DejavuMatch; 3], n: &mut usize| -> c_int {
        // SAFETY: live handle, `d.len()` floats, room for 3 matches, writable count.
        unsafe {
            dejavu::dejavu_query_descriptor(
                h,
                d.as_ptr(),
                d.len(),
                3,
                5000,
                m.as_mut_ptr(),
                n,
                std::ptr::null_mut(),
            )
        }
    };
    assert_eq!(query(rec.descriptor, &mut m, &mut n), dejavu::DEJAVU_OK, "{}", last_error());
    assert_eq!(n, 3);
    assert!(m[0].distance <= 1e-4, "frame {} found at {:?}", rec.seq, m[0]);
    assert!(m.windows(2).all(|w| w[0].distance <= w[1].distance), "nearest first: {m:?}");

    let longer: Vec<f32> = rec.descriptor.iter().copied().chain([0.0]).collect();
    assert_eq!(query(&longer, &mut m, &mut n), dejavu::DEJAVU_ERR_WRONG_DIM, "{}", last_error());
    let named = format!("{} values", longer.len());
    assert!(last_error().contains(&named), "the mapper's message: {}", last_error());
    assert_eq!(n, 0, "no matches on an error");
    let mut nan = rec.descriptor.to_vec();
    nan[1] = f32::NAN;
    assert_eq!(query(&nan, &mut m, &mut n), dejavu::DEJAVU_ERR_NOT_FINITE, "{}", last_error());
    // SAFETY: live handle, room for 3 matches, writable count, no stats.
    let rc = unsafe {
        dejavu::dejavu_query_seq(
            h,
            123_456_789,
            3,
            5000,
            m.as_mut_ptr(),
            &mut n,
            std::ptr::null_mut(),
        )
    };
    assert_eq!(rc, dejavu::DEJAVU_ERR_UNKNOWN_SEQ, "{}", last_error());
    assert!(last_error().contains("123456789"), "the mapper's message: {}", last_error());
    // SAFETY: the handle from dejavu_connect, not used afterwards.
    unsafe { dejavu::dejavu_close(h) };
}

/// The README's C++ snippet ("Connect your robot") is code of the example this file compiles.
#[test]
fn readme_cpp_snippet_is_taken_from_watch_cpp() {
    let root = repo_root();
    let read =
        |p: &str| std::fs::read_to_string(root.join(p)).unwrap_or_else(|e| panic!("{p}: {e}"));
    let (readme, example) = (read("README.md"), read("clients/c/examples/watch.cpp"));
    let block = readme
        .split("```cpp\n")
        .nth(1)
        .and_then(|b| b.split("```").next())
        .expect("README.md has a ```cpp block");
    let mut code = 0;
    for line in block.lines() {
        let line = line.split("//").next().unwrap_or("").trim();
        if !line.is_empty() {
            assert!(example.contains(line), "README's C++ line not in watch.cpp: {line}");
            code += 1;
        }
    }
    assert!(code >= 5, "the snippet has code: {block}");
}
