//! `dejavu up` as an operator meets it, with the real processes: a supervisor killed with
//! SIGKILL takes its services with it and a new one starts cleanly over what it left; one
//! pipeline per prefix; a service's permanent error is not retried and is the last line; run
//! folders and map files are private and no planted link is followed; command-line durations
//! that mean nothing are refused; watch clients cannot lock out `query` and `stats`.

use std::io::{BufRead, BufReader};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use dejavu_client::Client;
use dejavu_tests::process::{Running, StopAtExit, alive, children_of, state};
use dejavu_tests::{TestPipeline, bin_dir, repo_root, signal};

/// A pipeline whose source loops (it runs until stopped), at `fps`.
fn looping(name: &str, fps: u32) -> TestPipeline {
    TestPipeline::new(name, &format!("loop = true\nfps = {fps}"), 0.5, 10)
}

/// Waits until the mapper of `p` has stored a frame (statistics over a query-only client).
fn wait_for_frames(p: &TestPipeline, up: &mut Running) {
    let client =
        Client::connect_queries(&p.load_config().endpoint(), &format!("test-probe-{}", up.pid()))
            .expect("connect a query client to the pipeline");
    let t = Instant::now();
    loop {
        if client.stats(Duration::from_millis(500)).is_ok_and(|r| r.stats.frames > 0) {
            return;
        }
        if let Some(st) = up.exited() {
            panic!("dejavu up exited ({st}) before storing a frame:\n{}", up.stderr());
        }
        assert!(t.elapsed() < Duration::from_secs(180), "no frame stored:\n{}", up.stderr());
    }
}

/// The private folder of `prefix` under the runtime folder `runtime`.
fn pipeline_folder(runtime: &Path, prefix: &str) -> PathBuf {
    runtime.join("pipelines").join(format!("pipeline-{}", prefix.replace('/', "%")))
}

fn run_folders(folder: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(folder)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.path())
                .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("run-")))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn a_killed_supervisor_takes_its_services_and_a_new_one_starts_cleanly() {
    let p = looping("killsup", 10);
    let mut up = Running::start(&p);
    wait_for_frames(&p, &mut up);
    let services = children_of(up.pid());
    assert_eq!(services.len(), 3, "ingest, extractor, mapper: {services:?}");
    let folder = pipeline_folder(&dejavu_protocol::runtime::dir().expect("runtime"), &p.prefix);
    assert_eq!(run_folders(&folder).len(), 1, "one run folder while it runs");

    signal(up.pid(), libc::SIGKILL);
    let killed = Instant::now();
    let _ = up.child.wait();
    while services.iter().any(|&s| alive(s)) {
        assert!(
            killed.elapsed() < Duration::from_secs(30),
            "services still alive 30 s after the supervisor was killed: {:?}",
            services.iter().filter(|&&s| alive(s)).collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    eprintln!("services gone {:?} after SIGKILL of dejavu up", killed.elapsed());

    // the next one takes the prefix, removes the stale run folder and runs
    let mut again = Running::start(&p);
    wait_for_frames(&p, &mut again);
    assert_eq!(run_folders(&folder).len(), 1, "the killed run's folder was removed");
    let (_, err) = again.interrupt();
    assert!(!err.contains("in use"), "{err}");
    assert!(run_folders(&folder).is_empty(), "the run folder is removed on exit");
}

/// The supervisor's rule that an extractor which crashes after ingest exited 0 is not
/// restarted: ingest exits 0 only once the extractor said it leaves (every frame stored, the
/// last end of stream acknowledged), so a new one would have nothing to do. The window between
/// the extractor's word and its exit is microseconds; it is held open by the extractor itself,
/// which stops (SIGSTOP) at its exit ([`StopAtExit`]), after its `main` returned. Once ingest
/// has exited, the stopped extractor is killed with SIGKILL: `dejavu up` must say so, not start
/// another, and end the run as a finished source does (status 0, the summary, no restart), the
/// map holding every seq once.
#[test]
fn an_extractor_crashing_after_ingest_exited_0_is_not_restarted() {
    const FRAMES: u64 = 222;
    let p = TestPipeline::new("crash-after-ingest", "fps = 0", 0.68, 30);
    let stop = StopAtExit::build(p.dir.path());
    let mut up = Running::spawn(stop.apply(&mut p.up_command(), "dejavu-extractor"));
    let minute = Duration::from_secs(60);
    up.wait_until("dejavu up starts ingest", 5 * minute, |up| {
        dejavu_tests::process::child_of(up.pid(), "dejavu-ingest").is_some()
    });
    let ingest = up.service("dejavu-ingest");
    let extractor = up.service("dejavu-extractor");
    up.wait_until("the extractor stops itself at its exit", 5 * minute, |_| {
        state(extractor) == Some('T')
    });
    assert!(
        up.stderr().contains("the mapper acknowledged end of stream and ingest is finished"),
        "the extractor stopped at its exit after it said it leaves:\n{}",
        up.stderr()
    );
    // ingest heard that the extractor leaves and exits 0 (the supervisor reaps it, or it is a
    // zombie that the supervisor's next look reads before the extractor's end)
    up.wait_until("ingest exits once the extractor said it leaves", minute, |_| !alive(ingest));
    signal(extractor, libc::SIGKILL);
    let status = up.wait(2 * minute);
    let (out, err) = (up.stdout(), up.stderr());
    assert!(status.success(), "dejavu up: {status}\nstdout:\n{out}\nstderr:\n{err}");
    assert!(
        err.contains(
            "[up] dejavu-extractor exited (killed by signal 9) after its work was done; not restarted"
        ),
        "the supervisor names the crash and does not restart it:\n{err}"
    );
    let unwanted = ["exited abnormally", "restarting", "giving up", "did not acknowledge end of"];
    for not in unwanted {
        assert!(!err.contains(not), "'{not}' in the supervisor's output:\n{err}");
    }
    assert!(out.contains("dejavu run summary"), "the summary of a finished run:\n{out}");
    assert!(!out.contains("restarted"), "no service restarted:\n{out}");
    assert!(!err.contains("stopped by signal"), "the run finished, not interrupted:\n{err}");
    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let seqs: Vec<u64> = map.records().map(|r| r.seq).collect();
    assert_eq!(seqs, (0..FRAMES).collect::<Vec<u64>>(), "every seq once, in order ({report})");
}

#[test]
fn a_second_pipeline_on_the_same_prefix_is_refused_naming_it_and_the_holder() {
    let first = looping("sameprefix", 10);
    let mut up = Running::start(&first);
    wait_for_frames(&first, &mut up);

    let second = looping("sameprefix", 10);
    assert_eq!(first.prefix, second.prefix);
    assert_ne!(first.map_file, second.map_file);
    let (st, err) = second.up_to_end();
    assert!(!st.success(), "the second pipeline started:\n{err}");
    let last = err.lines().last().unwrap_or_default();
    assert!(last.contains(&format!("'{}'", second.prefix)), "{last}");
    assert!(last.contains(&format!("pid {}", up.pid())), "{last}");
    assert!(!second.map_file.exists(), "refused before any service started");
    up.interrupt();
}

#[test]
fn a_permanent_error_is_not_retried_and_is_the_last_line() {
    let p = looping("permanent", 0);
    // more search threads than any machine gives: the mapper refuses at start
    let mut text = std::fs::read_to_string(&p.config).expect("read config");
    text.push_str("threads = 100000\n");
    std::fs::write(&p.config, text).expect("write config");
    let t = Instant::now();
    let (st, err) = p.up_to_end();
    let took = t.elapsed();
    eprintln!("permanent error reported {took:?} after start");
    assert_eq!(st.code(), Some(i32::from(dejavu_protocol::EXIT_PERMANENT)), "{st}:\n{err}");
    assert!(!err.contains("restarting"), "a permanent error was retried:\n{err}");
    let last = err.lines().last().unwrap_or_default();
    assert!(last.contains("dejavu-mapper"), "{last}");
    assert!(last.contains("mapper.threads"), "the service's own message is the last line: {last}");
}

#[test]
fn run_folders_and_maps_are_private_and_planted_links_are_not_followed() {
    let p = TestPipeline::new("links", "max_frames = 3", 0.5, 10);
    let tmp = tempfile::tempdir().expect("tempdir");
    let victim = tmp.path().join("victim");
    std::fs::create_dir(&victim).expect("mkdir");
    std::fs::write(victim.join("config.toml"), "victim\n").expect("write");
    let uid = dejavu_protocol::runtime::euid();
    let up_cmd = |tmpdir: &Path| {
        // the old predictable run folder, $TMPDIR/dejavu-up-<pid>, planted as a link to the victim
        // by the shell that then becomes dejavu up (same pid)
        let script = format!(
            "ln -s '{}' \"$TMPDIR/dejavu-up-$$\" && exec '{}' up --config '{}'",
            victim.display(),
            bin_dir().join("dejavu").display(),
            p.config.display()
        );
        let out = Command::new("sh")
            .arg("-c")
            .arg(script)
            .env_remove("XDG_RUNTIME_DIR")
            .env("TMPDIR", tmpdir)
            .env("DEJAVU_MODELS", repo_root().join("models"))
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .output()
            .expect("run dejavu up");
        (out.status, String::from_utf8_lossy(&out.stderr).into_owned())
    };

    // a clean private runtime folder: the run works, nothing goes through the link
    let clean = tmp.path().join("clean");
    std::fs::create_dir(&clean).expect("mkdir");
    let (st, err) = up_cmd(&clean);
    assert!(st.success(), "{st}:\n{err}");
    assert_eq!(std::fs::read_to_string(victim.join("config.toml")).expect("read"), "victim\n");
    let runtime = clean.join(format!("dejavu-{uid}"));
    let mode = |p: &Path| std::fs::metadata(p).expect("stat").permissions().mode() & 0o777;
    assert_eq!(mode(&runtime), 0o700);
    assert_eq!(mode(&runtime.join("iceoryx2")), 0o700, "iceoryx2's root is private");
    let folder = pipeline_folder(&runtime, &p.prefix);
    assert_eq!(mode(&folder), 0o700);
    assert!(run_folders(&folder).is_empty(), "the run folder is removed on exit");
    assert_eq!(mode(&p.map_file), 0o600, "the map file is private");

    // the runtime folder itself planted as a link (another user could create it first)
    let planted = tmp.path().join("planted");
    std::fs::create_dir(&planted).expect("mkdir");
    std::os::unix::fs::symlink(&victim, planted.join(format!("dejavu-{uid}"))).expect("symlink");
    let (st, err) = up_cmd(&planted);
    assert!(!st.success(), "started over a planted runtime folder:\n{err}");
    assert!(err.contains("symbolic link"), "{err}");
    let names: Vec<_> =
        std::fs::read_dir(&victim).expect("ls").flatten().map(|e| e.file_name()).collect();
    assert_eq!(names, ["config.toml"], "nothing written into the link's target");

    // the prefix's lock planted as a link inside a private runtime folder
    let locked = tmp.path().join("locked");
    std::fs::create_dir(&locked).expect("mkdir");
    let folder = pipeline_folder(&locked.join(format!("dejavu-{uid}")), &p.prefix);
    std::fs::create_dir_all(&folder).expect("mkdir");
    for d in [
        locked.join(format!("dejavu-{uid}")),
        folder.parent().expect("parent").into(),
        folder.clone(),
    ] {
        std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o700)).expect("chmod");
    }
    std::os::unix::fs::symlink(victim.join("config.toml"), folder.join("lock")).expect("symlink");
    let (st, err) = up_cmd(&locked);
    assert!(!st.success(), "started over a planted lock:\n{err}");
    assert!(err.contains("lock"), "{err}");
    assert_eq!(std::fs::read_to_string(victim.join("config.toml")).expect("read"), "victim\n");
}

#[test]
fn meaningless_timeouts_are_refused_by_the_command_line() {
    let p = TestPipeline::new("timeouts", "", 0.5, 10);
    for (cmd, value, says) in [
        ("query", "inf", "finite"),
        ("query", "nan", "finite"),
        ("query", "-1", "negative"),
        ("stats", "inf", "finite"),
        ("stats", "1e300", "limit"),
    ] {
        let mut c = Command::new(bin_dir().join("dejavu"));
        c.arg(cmd).arg("--config").arg(&p.config);
        if cmd == "query" {
            c.args(["--seq", "0"]);
        }
        let out = c.arg(format!("--timeout={value}")).output().expect("run dejavu");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{cmd} --timeout {value}: {}\n{err}", out.status);
        assert!(err.contains("--timeout") && err.contains(says), "{cmd} --timeout {value}:\n{err}");
    }
}

#[test]
fn watch_clients_do_not_lock_out_query_and_stats() {
    let p = looping("clients", 10);
    let mut up = Running::start(&p);
    wait_for_frames(&p, &mut up);
    // more watchers than transport.max_clients (16): the extra ones are refused naming the limit
    let mut watchers: Vec<Child> = (0..20)
        .map(|_| {
            Command::new(bin_dir().join("dejavu"))
                .arg("watch")
                .arg("--config")
                .arg(&p.config)
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .expect("start dejavu watch")
        })
        .collect();
    let (mut connected, mut refusals) = (0, Vec::new());
    for w in &mut watchers {
        // connected: it says it is watching; refused: its stderr ends with the error
        let mut r = BufReader::new(w.stderr.take().expect("stderr piped"));
        let mut said = String::new();
        loop {
            let mut line = String::new();
            if r.read_line(&mut line).map_or(true, |n| n == 0) {
                refusals.push(said);
                break;
            }
            if line.contains("watching") {
                connected += 1;
                std::thread::spawn(move || std::io::copy(&mut r, &mut std::io::sink()));
                break;
            }
            said.push_str(&line);
        }
    }
    assert!(connected >= 14, "{connected} watchers connected; refusals: {refusals:?}");
    assert!(!refusals.is_empty(), "20 watchers on a pipeline admitting 16 were all accepted");
    for r in &refusals {
        assert!(r.contains("transport.max_clients"), "a refusal names the limit: {r}");
    }
    for args in [vec!["stats"], vec!["query", "--seq", "0", "--k", "1"]] {
        let out = Command::new(bin_dir().join("dejavu"))
            .args(&args)
            .arg("--config")
            .arg(&p.config)
            .output()
            .expect("run dejavu");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{args:?} with {connected} watchers: {}\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(text.contains("map:") || text.contains("match"), "{args:?}: {text}");
    }
    for w in &mut watchers {
        let _ = w.kill();
        let _ = w.wait();
    }
    up.interrupt();
}
