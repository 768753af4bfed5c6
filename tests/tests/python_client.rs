//! The Python client (`clients/python`, `import dejavu_client`) against the real processes:
//! its ctypes mirrors equal the layout the Rust side measures (`clients/python/tests/
//! test_layout.py` against `wire_layout.json`, which `shared/protocol/tests/wire_layout.rs`
//! checks against the Rust types); during a Corridor run it receives the closures the Rust
//! `dejavu-client` receives, and so does the README's Python snippet
//! (`clients/python/examples/watch.py`, which the README quotes verbatim); over the run's map
//! its `query_seq`, `query_descriptor` and `stats` answer what the Rust client is answered, and a
//! refused query or a pipeline nobody serves raise exceptions with the mapper's message.
//!
//! The Python code runs from the source tree (`PYTHONPATH=clients/python`). Python 3 with the
//! `iceoryx2==0.10.0` and `numpy` packages missing: the test fails under DEJAVU_REQUIRE_DATA=1
//! (CI installs them) and says what it skipped otherwise.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use dejavu_client::{Client, ClientError, LoopClosure, Reply};
use dejavu_tests::{TestPipeline, follow, repo_root, signal};

/// The iceoryx2 release of the Rust workspace (Cargo.lock), which the Python package pins.
const ICEORYX2: &str = "0.10.0";
/// Stored frames the queries ask about.
const SEQS: [u64; 4] = [0, 60, 150, 221];
/// The frame whose stored descriptor is queried back.
const DESCRIPTOR_SEQ: u64 = 150;
const K: u32 = 5;

/// True (the test returns) when `what` is missing and DEJAVU_REQUIRE_DATA is not 1 (then it
/// fails naming `what`).
fn missing(what: &str) -> bool {
    dejavu_dataset::test_support::missing(what);
    true
}

fn python_dir() -> PathBuf {
    repo_root().join("clients/python")
}

/// `python3` with the source tree's package first on the path, and SIGINT at its default: a
/// test run may inherit it ignored (a background job of a non-interactive shell ignores SIGINT),
/// and Python then installs no KeyboardInterrupt handler, so the Ctrl-C this test sends to the
/// README's snippet would be lost and the test would wait for it forever.
fn python() -> Command {
    use std::os::unix::process::CommandExt;
    let mut c = Command::new("python3");
    c.env("PYTHONPATH", python_dir()).env("PYTHONUNBUFFERED", "1");
    // SAFETY: the closure runs between fork and exec and calls only signal(2), which is
    // async-signal-safe; it allocates nothing and takes no lock.
    unsafe {
        c.pre_exec(|| {
            libc::signal(libc::SIGINT, libc::SIG_DFL);
            Ok(())
        });
    }
    c
}

/// False (after `missing`) when python3, iceoryx2 0.10.0 or numpy is not there.
fn python_ready() -> bool {
    let probe = format!(
        "import importlib.metadata as m, numpy, iceoryx2; v = m.version('iceoryx2'); \
         assert v == '{ICEORYX2}', 'iceoryx2 ' + v"
    );
    let ok = python().args(["-c", &probe]).output().is_ok_and(|o| o.status.success());
    ok || !missing(&format!(
        "python3 with iceoryx2=={ICEORYX2} and numpy (python3 -m pip install iceoryx2=={ICEORYX2} numpy ./clients/python)"
    ))
}

#[test]
fn ctypes_mirrors_equal_the_measured_wire_layout() {
    if !python_ready() {
        return;
    }
    let out =
        python().arg(python_dir().join("tests/test_layout.py")).output().expect("python3 starts");
    let text =
        format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "clients/python/tests/test_layout.py failed:\n{text}");
    assert!(text.contains("OK") && !text.contains("skipped"), "{text}");
}

/// Lines a child prints, read on a thread.
fn lines(stdout: ChildStdout) -> Receiver<String> {
    let (tx, rx) = channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

/// Waits (bounded) for a line starting with `start`; panics with what came instead.
fn expect_line(rx: &Receiver<String>, start: &str, child: &str) -> String {
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut seen = Vec::new();
    while Instant::now() < deadline {
        if let Ok(l) = rx.recv_timeout(Duration::from_millis(200)) {
            if l.starts_with(start) {
                return l;
            }
            seen.push(l);
        }
    }
    panic!("{child}: no line starting with '{start}' within 60 s; printed: {seen:?}")
}

fn stderr_of(child: &mut Child) -> String {
    let mut s = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = e.read_to_string(&mut s);
    }
    s
}

/// `closure Q M STATUS BITS LAYER`, the Python check's format.
fn closure_line(c: &LoopClosure) -> String {
    let m = c.matched().map_or("none".to_owned(), |m| m.to_string());
    format!(
        "closure {} {m} {} {:08x} {}",
        c.query_seq,
        c.status_name(),
        c.distance.to_bits(),
        c.layer.as_str()
    )
}

/// `SEQ:BITS ...`, the Python check's format.
fn matches_line(r: &Reply) -> String {
    let v: Vec<String> =
        r.matches.iter().map(|m| format!("{}:{:08x}", m.seq, m.distance.to_bits())).collect();
    v.join(" ")
}

fn refused_line(what: &str, r: Result<Reply, ClientError>) -> String {
    match r {
        Err(ClientError::Refused { status, message }) => {
            format!("refused {what} {status} {}|{message}", dejavu_protocol::status::name(status))
        }
        other => panic!("{what}: the Rust client was answered {other:?}"),
    }
}

#[test]
fn python_client_sees_what_the_rust_client_sees() {
    if !python_ready() {
        return;
    }
    let readme = std::fs::read_to_string(repo_root().join("README.md")).expect("README.md reads");
    let snippet = std::fs::read_to_string(python_dir().join("examples/watch.py"))
        .expect("clients/python/examples/watch.py reads");
    assert!(
        readme.contains(&format!("```python\n{snippet}```")),
        "README.md quotes clients/python/examples/watch.py verbatim in a ```python block"
    );

    let p = TestPipeline::new("python", "", 0.68, 30);
    let cfg = p.load_config();
    let client = Client::connect(&cfg.endpoint(), &format!("{}-rust-client", p.prefix))
        .expect("the client connects");
    let out = p.dir.path().join("closures.txt");
    let mut check = python()
        .arg(python_dir().join("tests/pipeline_check.py"))
        .arg("closures")
        .arg(&p.config)
        .arg(&out)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 starts");
    let check_out = lines(check.stdout.take().expect("piped stdout"));
    let mut watch = python()
        .arg(python_dir().join("examples/watch.py"))
        .arg(&p.config)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 starts");
    let watch_out = lines(watch.stdout.take().expect("piped stdout"));
    expect_line(&check_out, "ready", "pipeline_check.py");
    let watching = expect_line(&watch_out, "watching", "examples/watch.py");
    assert!(watching.contains(&format!("{}/closures", p.prefix)), "{watching}");

    // the run: the Rust client follows it to its end
    let closures = follow(&client, &mut p.up_command(), |_| {}).seen.decisions;
    assert!(!closures.is_empty(), "the run closes loops at this threshold");

    // the check script: stdin closed, it drains and writes what it received
    drop(check.stdin.take());
    let st = check.wait().expect("the child is waited for");
    assert!(st.success(), "pipeline_check.py closures: {st}\n{}", stderr_of(&mut check));
    let py = std::fs::read_to_string(&out).unwrap_or_else(|e| panic!("{}: {e}", out.display()));
    let want: Vec<String> = closures.iter().map(closure_line).collect();
    let got: Vec<&str> = py.lines().collect();
    assert_eq!(got, want, "the Python client received the Rust client's closures");

    // the README snippet printed one line per closure, then is stopped with Ctrl-C
    let mut printed = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(120);
    while printed.len() < closures.len() && Instant::now() < deadline {
        if let Ok(l) = watch_out.recv_timeout(Duration::from_millis(200)) {
            printed.push(l);
        }
    }
    signal(watch.id() as i32, libc::SIGINT);
    let _ = watch.wait();
    let watch_err = stderr_of(&mut watch);
    let heads: Vec<String> = printed
        .iter()
        .map(|l| l.split(" (distance").next().unwrap_or_default().to_owned())
        .collect();
    let want_heads: Vec<String> = closures
        .iter()
        .map(|c| format!("frame {} revisits frame {}", c.query_seq, c.match_seq))
        .collect();
    assert_eq!(heads, want_heads, "examples/watch.py printed every closure\nstderr:\n{watch_err}");

    // the stored descriptor of one frame, from the map file, to query back
    let (map, _) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    assert_eq!(map.records().count(), 222, "the run stored every frame");
    let Some(rec) = map.records().find(|r| r.seq == DESCRIPTOR_SEQ) else {
        panic!("seq {DESCRIPTOR_SEQ} is not in the map")
    };
    let descriptor = rec.descriptor.to_vec();
    let dfile = p.dir.path().join("descriptor.f32");
    let bytes: Vec<u8> = descriptor.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&dfile, bytes).expect("the descriptor file is written");

    // again over the same map, slowly and without end, so that the map holds still while both
    // clients query it (every frame of the replay is one the map already holds)
    let text = std::fs::read_to_string(&p.config).expect("the test config reads");
    let text = text.replacen("[model]", "fps = 0.5\nloop = true\n[model]", 1);
    std::fs::write(&p.config, text).expect("the test config is written");
    let mut up = p.up();
    let mut stats = None;
    for _ in 0..600 {
        if let Ok(r) = client.stats(Duration::from_millis(500)) {
            stats = Some(r);
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let Some(before) = stats else { panic!("the mapper of the second run never answered") };
    assert_eq!(before.stats.frames, 222, "the second run starts over the full map");

    let qout = p.dir.path().join("queries.txt");
    let seqs: Vec<String> = SEQS.iter().map(u64::to_string).collect();
    let q = python()
        .arg(python_dir().join("tests/pipeline_check.py"))
        .arg("queries")
        .arg(&p.config)
        .arg(&dfile)
        .arg(seqs.join(","))
        .arg(&qout)
        .output()
        .expect("python3 starts");
    assert!(
        q.status.success(),
        "pipeline_check.py queries: {}\n{}",
        q.status,
        String::from_utf8_lossy(&q.stderr)
    );
    let py = std::fs::read_to_string(&qout).unwrap_or_else(|e| panic!("{}: {e}", qout.display()));
    let py: BTreeMap<String, String> = py
        .lines()
        .map(|l| {
            let (kind, rest) = l.split_once(' ').unwrap_or((l, ""));
            match kind {
                "query_seq" | "refused" => {
                    let (key, rest) = rest.split_once(' ').unwrap_or((rest, ""));
                    (format!("{kind} {key}"), rest.to_owned())
                }
                _ => (kind.to_owned(), rest.to_owned()),
            }
        })
        .collect();
    let get = |k: &str| py.get(k).cloned().unwrap_or_else(|| panic!("no '{k}' line: {py:?}"));

    let wait = Duration::from_secs(5);
    let rust = client.stats(wait).expect("the mapper answers stats");
    let s = rust.stats;
    assert_eq!(
        get("stats"),
        format!(
            "frames={} dim={} first_seq={} last_seq={} model={} layer={}",
            s.frames, s.dim, s.first_seq, s.last_seq, s.model, s.layer
        ),
        "stats as the Rust client reads them"
    );
    // stage summaries appear as the replay's frames pass: as many or more a moment later
    let stages = get("stages");
    let names: Vec<&str> = stages.split(',').filter(|n| !n.is_empty()).collect();
    assert!(names.len() <= rust.stages.len(), "{stages} vs {} stages", rust.stages.len());
    assert!(names.iter().all(|n| !n.starts_with("stage ")), "every stage named: {stages}");
    for seq in SEQS {
        let r = client.query_seq(seq, K, wait).expect("the mapper answers the query by seq");
        assert_eq!(r.matches.len(), K as usize);
        assert_eq!(get(&format!("query_seq {seq}")), matches_line(&r), "query_seq({seq})");
    }
    let r = client
        .query_descriptor(&descriptor, K, wait)
        .expect("the mapper answers the query by descriptor");
    let best = r.matches.first().map(|m| (m.seq, m.distance));
    assert!(
        best.is_some_and(|(seq, d)| seq == DESCRIPTOR_SEQ && d.abs() < 1e-3),
        "a stored descriptor finds its own frame first: {best:?}"
    );
    assert_eq!(get("query_descriptor"), matches_line(&r), "query_descriptor");
    let unknown = refused_line("unknown_seq", client.query_seq(123_456_789, K, wait));
    assert!(unknown.contains("123456789"), "{unknown}");
    assert_eq!(format!("refused unknown_seq {}", get("refused unknown_seq")), unknown);
    let wrong = refused_line("wrong_dim", client.query_descriptor(&descriptor[..7], K, wait));
    assert_eq!(format!("refused wrong_dim {}", get("refused wrong_dim")), wrong);
    let timeout = get("timeout");
    assert!(
        timeout.contains(&format!("'{}-nobody'", p.prefix)) && timeout.contains("within 0.3 s"),
        "{timeout}"
    );
    let after = client.stats(wait).expect("the mapper answers stats").stats.frames;
    assert_eq!(after, 222, "the map held still while both clients queried it");

    signal(up.id() as i32, libc::SIGTERM);
    let st = up.wait().expect("the child is waited for");
    assert!(st.success(), "clean shutdown on SIGTERM: {st}");
    drop(client);
    p.cleanup();
}
