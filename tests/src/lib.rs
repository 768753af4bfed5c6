//! # dejavu-tests
//!
//! Integration tests across the real dejavu processes (`tests/*.rs`): `dejavu up` starts
//! dejavu-ingest, dejavu-extractor and dejavu-mapper as separate OS processes over iceoryx2, and
//! the tests talk to them with dejavu-client. The binaries must be built first:
//! `cargo build --bins && cargo test -p dejavu-tests`. This library holds the shared helpers:
//! locating the binaries, writing a per-test config with a unique service prefix, running and
//! stopping `dejavu up`, following a run with a client to its end ([`follow`]), copying the
//! bundled Corridor's images, and the processes of a running pipeline ([`process`]: output
//! drained, services found, held with SIGSTOP).

pub mod faults;
pub mod process;

use std::collections::BTreeSet;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use dejavu_client::{Client, ClientError, LoopClosure, MapAck, Options};
use dejavu_protocol::ACK_DUPLICATE;

/// The repository root (this crate lives in `tests/`).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .canonicalize()
        .unwrap_or_else(|_| PathBuf::from(".."))
}

/// `target/<profile>/` holding the binaries, found from the test executable
/// (`target/<profile>/deps/<test>-<hash>`). Panics with the build command when a binary is missing.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    let dir = exe.parent().and_then(Path::parent).map(Path::to_path_buf).unwrap_or_default();
    for b in ["dejavu", "dejavu-ingest", "dejavu-extractor", "dejavu-mapper"] {
        assert!(
            dir.join(b).is_file(),
            "{} missing: build the binaries first (cargo build --bins, same profile as the tests)",
            dir.join(b).display()
        );
    }
    dir
}

/// A per-test pipeline: temp folder, config file with a unique prefix, map file.
pub struct TestPipeline {
    pub dir: tempfile::TempDir,
    pub config: PathBuf,
    pub map_file: PathBuf,
    pub prefix: String,
}

impl TestPipeline {
    /// Writes a config over the bundled Corridor sequence with the single-frame rule
    /// (`matcher = "single"` at `threshold`); `extra_source` is appended to the `[source]` section.
    pub fn new(name: &str, extra_source: &str, threshold: f32, exclude_window: u64) -> Self {
        let mapper = format!(
            "exclude_window = {exclude_window}\nmatcher = \"single\"\nthreshold = {threshold}\n"
        );
        Self::with_mapper(name, extra_source, &mapper)
    }

    /// As [`TestPipeline::new`], with `mapper` (the loop rule's keys: `exclude_window`,
    /// `matcher`, `[mapper.sequence]`, ...) appended to the `[mapper]` section, which comes last.
    /// The config names the map session `test` (`mapper.session`), so that every run of a test
    /// pipeline continues the one session of its map, as a restarted mapper does, unless
    /// `dejavu up --session NAME` gives another.
    pub fn with_mapper(name: &str, extra_source: &str, mapper: &str) -> Self {
        let dir = tempfile::tempdir().expect("a temporary folder for the test pipeline");
        let root = repo_root();
        let prefix = format!("djtest-{name}-{}", std::process::id());
        let map_file = dir.path().join("map.djm");
        let text = format!(
            r#"[system]
prefix = "{prefix}"
iceoryx2_config = "{ice}"
restart_backoff_ms = 100
[source]
folders = ["{r}/data/corridor/ref", "{r}/data/corridor/query"]
{extra_source}
[model]
name = "squeezenet"
layers = ["pool5"]
backend = "cpu"
[mapper]
layer = "pool5"
map_file = "{map}"
session = "test"
{mapper}
"#,
            ice = root.join("configs/iceoryx2.toml").display(),
            r = root.display(),
            map = map_file.display(),
        );
        let config = dir.path().join("pipeline.toml");
        std::fs::write(&config, text).expect("write the test pipeline's config");
        Self { dir, config, map_file, prefix }
    }

    pub fn load_config(&self) -> dejavu_config::Config {
        dejavu_config::Config::load(&self.config).expect("the test pipeline's config loads")
    }

    /// Puts `source` (`[source]` keys: other `folders`, an `mcap` and its `topic`, ...) in place
    /// of the config's Corridor folders.
    pub fn replace_corridor_folders(&self, source: &str) {
        let r = repo_root().display().to_string();
        let folders = format!("folders = [\"{r}/data/corridor/ref\", \"{r}/data/corridor/query\"]");
        let text = std::fs::read_to_string(&self.config).expect("read the test pipeline's config");
        assert!(text.contains(&folders), "the config has no '{folders}'");
        std::fs::write(&self.config, text.replacen(&folders, source, 1))
            .expect("write the test pipeline's config");
    }

    /// The command `dejavu up` on this config (stdout and stderr piped), to start as it is
    /// ([`TestPipeline::up`]) or with more environment.
    pub fn up_command(&self) -> Command {
        let mut cmd = Command::new(bin_dir().join("dejavu"));
        cmd.arg("up")
            .arg("--config")
            .arg(&self.config)
            .env("DEJAVU_MODELS", repo_root().join("models"))
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        cmd
    }

    /// Starts `dejavu up` (stdout and stderr piped).
    pub fn up(&self) -> Child {
        self.up_command().spawn().expect("start dejavu up")
    }

    /// Runs `dejavu up` to its end (a run expected to stop by itself, such as a refused start):
    /// its exit status and stderr.
    pub fn up_to_end(&self) -> (ExitStatus, String) {
        self.up_to_end_with(&[])
    }

    /// As [`TestPipeline::up_to_end`], `dejavu up` given the further arguments `args`
    /// (`--session NAME`).
    pub fn up_to_end_with(&self, args: &[&str]) -> (ExitStatus, String) {
        let mut up = self.up_command().args(args).spawn().expect("start dejavu up");
        let output = Drained::start(&mut up);
        let status = up.wait().expect("wait for dejavu up");
        (status, output.finish().1)
    }

    /// A client of this pipeline (node `<prefix>-test-client`) with the subscriptions of `opts`.
    pub fn connect(&self, opts: Options) -> Client {
        let name = format!("{}-test-client", self.prefix);
        Client::connect_with(&self.load_config().endpoint(), &name, opts)
            .expect("the client connects")
    }

    /// `dejavu up --session NAME` followed to its end ([`follow`]) by a new client subscribed
    /// to the closures, the candidates and the acks.
    pub fn up_session(&self, session: &str) -> Followed {
        let client = self.connect(Options { candidates: true, ..Options::ALL });
        follow(&client, self.up_command().arg("--session").arg(session), |_| {})
    }

    /// Removes what dead nodes of this test left in shared memory.
    pub fn cleanup(&self) {
        if let Ok(ice) =
            dejavu_protocol::ports::iceoryx2_config(&repo_root().join("configs/iceoryx2.toml"))
        {
            dejavu_protocol::ports::cleanup_dead_nodes(&ice);
        }
    }
}

/// A failing test never leaks its pipeline: `dejavu up` processes started with this test's config
/// and the services they supervise are killed, their run folders removed, and what the dead
/// nodes left in shared memory cleaned.
impl Drop for TestPipeline {
    fn drop(&mut self) {
        let config = self.config.to_string_lossy().into_owned();
        let ups = find_processes(&["dejavu", " up ", config.as_str()]);
        // The services run with a config in `<runtime>/pipelines/pipeline-<prefix>/run-*/`.
        let run_dirs = format!("pipeline-{}/run-", self.prefix);
        for &up in &ups {
            signal(up, libc::SIGKILL);
        }
        for service in find_processes(&[run_dirs.as_str()]) {
            signal(service, libc::SIGKILL);
        }
        if !ups.is_empty() {
            // Give the kernel a moment to retire the processes so their nodes read as dead.
            for _ in 0..50 {
                if find_processes(&[run_dirs.as_str()]).is_empty() {
                    break;
                }
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            // A killed supervisor leaves its run folder behind.
            if let Ok(runtime) = dejavu_protocol::runtime::dir() {
                let pipeline = runtime.join("pipelines").join(format!("pipeline-{}", self.prefix));
                for e in std::fs::read_dir(&pipeline).into_iter().flatten().flatten() {
                    if e.file_name().to_string_lossy().starts_with("run-") {
                        let _ = std::fs::remove_dir_all(e.path());
                    }
                }
            }
        }
        self.cleanup();
    }
}

/// The bundled Corridor's images (`data/corridor/ref`, then `query`, each folder's JPEG files
/// in name order: the traversal of the test pipeline's `source.folders`).
pub fn corridor_images() -> Vec<PathBuf> {
    let mut all = Vec::new();
    for d in ["ref", "query"] {
        let src = repo_root().join("data/corridor").join(d);
        let rd = std::fs::read_dir(&src)
            .map_err(|e| format!("{}: {e}", src.display()))
            .expect("the bundled Corridor folder is readable");
        let mut files: Vec<_> = rd
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "jpg"))
            .collect();
        files.sort();
        all.extend(files);
    }
    all
}

/// Every image of `p`'s source folders, in the source's order, described offline as the
/// extractor describes it: dejavu-image's preprocessing, then dejavu-engine's CPU backend to the
/// config's first `model.layers` layer. One descriptor a row.
pub fn offline_descriptors(p: &TestPipeline) -> Vec<Vec<f32>> {
    let cfg = p.load_config();
    let mut images = Vec::new();
    for f in &cfg.source.folders {
        images.extend(dejavu_dataset::list_images(f).expect("the image folder lists"));
    }
    let search = dejavu_net::SearchPath::standard(&[repo_root().join("models")], "test");
    let model = dejavu_net::load_model(&cfg.model.name, &search).expect("the model loads");
    let backend = dejavu_engine::CpuBackend::new(&model, 2).expect("the CPU backend builds");
    let mut pre =
        dejavu_image::Preprocessor::new(model.preprocess.clone()).expect("the preprocessor builds");
    let mut ex = dejavu_engine::Extractor::new(model, Box::new(backend));
    let mut input = vec![0.0; ex.input_len()];
    let mut rows = Vec::new();
    for img in &images {
        let rgb = dejavu_image::load_rgb(img).expect("the image decodes");
        pre.run(&rgb, &mut input).expect("the image preprocesses");
        let d = ex
            .describe_inputs(&input, 1, &cfg.model.layers)
            .expect("the network describes the input");
        let Some(row) = d.first().and_then(|d| d.row(0)) else { panic!("no descriptor") };
        rows.push(row.to_vec());
    }
    rows
}

/// Copies the first `n` Corridor images ([`corridor_images`]) into the new folder `dst` as
/// `00000.jpg`, `00001.jpg`, ..., each file's bytes through `edit(index, bytes)`; returns `dst`.
pub fn copy_corridor(
    dst: &Path,
    n: usize,
    mut edit: impl FnMut(usize, Vec<u8>) -> Vec<u8>,
) -> PathBuf {
    let files = corridor_images();
    assert!(files.len() >= n, "the bundled Corridor has {} images, not {n}", files.len());
    std::fs::create_dir_all(dst)
        .map_err(|e| format!("{}: {e}", dst.display()))
        .expect("create the folder for the copied images");
    for (i, f) in files.iter().take(n).enumerate() {
        let bytes = std::fs::read(f)
            .map_err(|e| format!("{}: {e}", f.display()))
            .expect("read a Corridor image");
        let to = dst.join(format!("{i:05}.jpg"));
        std::fs::write(&to, edit(i, bytes))
            .map_err(|e| format!("{}: {e}", to.display()))
            .expect("write the copied image");
    }
    dst.to_path_buf()
}

/// Pids of processes whose command line contains every one of `needles`.
pub fn find_processes(needles: &[&str]) -> Vec<i32> {
    let mut v = Vec::new();
    let Ok(rd) = std::fs::read_dir("/proc") else { return v };
    for e in rd.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else { continue };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if needles.iter().all(|n| cmd.contains(n)) {
            v.push(pid);
        }
    }
    v
}

/// Sends `sig` to `pid`.
pub fn signal(pid: i32, sig: i32) {
    // SAFETY: kill(2) with a pid we found among our own children.
    unsafe { libc::kill(pid, sig) };
}

/// A child's piped stdout and stderr, read on threads from its start. A pipe nobody reads blocks
/// its writer once the pipe's buffer (64 KiB on Linux) is full: a test that read `dejavu up`'s
/// log only after its exit would stall a long run until the test's deadline.
pub struct Drained {
    out: Option<std::thread::JoinHandle<String>>,
    err: Option<std::thread::JoinHandle<String>>,
}

impl Drained {
    /// Takes `child`'s piped stdout and stderr (either may be absent) and starts reading them.
    pub fn start(child: &mut Child) -> Self {
        fn read(
            pipe: Option<impl Read + Send + 'static>,
        ) -> Option<std::thread::JoinHandle<String>> {
            pipe.map(|mut r| {
                std::thread::spawn(move || {
                    let mut bytes = Vec::new();
                    let _ = r.read_to_end(&mut bytes);
                    String::from_utf8_lossy(&bytes).into_owned()
                })
            })
        }
        Drained { out: read(child.stdout.take()), err: read(child.stderr.take()) }
    }

    /// What the child wrote, once it has exited: (stdout, stderr).
    pub fn finish(self) -> (String, String) {
        let join = |h: Option<std::thread::JoinHandle<String>>| {
            h.map(|h| h.join().expect("a pipe reader does not panic")).unwrap_or_default()
        };
        (join(self.out), join(self.err))
    }
}

/// What a client has received so far from a run that [`follow`] follows.
pub struct Seen {
    /// The pid of the run's `dejavu up`.
    pub pid: i32,
    /// The decisions in arrival order: at each poll the accepted closures, then the rejected
    /// candidates where the client subscribed to them ([`Options::candidates`]).
    pub decisions: Vec<LoopClosure>,
    /// The acks of frames, in arrival order (the end of stream and the mapper's control acks,
    /// reset and gap, left out: they store nothing).
    pub acks: Vec<MapAck>,
}

impl Seen {
    /// Seqs acknowledged as newly stored (not as a frame the map already held).
    pub fn stored(&self) -> BTreeSet<u64> {
        self.acks.iter().filter(|a| a.flags & ACK_DUPLICATE == 0).map(|a| a.seq).collect()
    }

    /// How many acks said the map already held the frame (a frame sent twice).
    pub fn duplicates(&self) -> usize {
        self.acks.iter().filter(|a| a.flags & ACK_DUPLICATE != 0).count()
    }
}

/// A run [`follow`]ed to its end: what the client received, and `dejavu up`'s stdout (the run
/// summary) and stderr (the services' logs included).
pub struct Followed {
    pub seen: Seen,
    pub stdout: String,
    pub stderr: String,
}

/// How long [`follow`] waits for a run to end.
pub const RUN_LIMIT: Duration = Duration::from_secs(600);

/// Starts `up` (a [`TestPipeline::up_command`]) and follows the run with `client` until it
/// exits: every 200 ms (or sooner, when the mapper publishes) the closures, candidates and acks
/// received are added to what was [`Seen`], then `on_poll` is given it, to act mid-run (kill a
/// service once enough frames are stored). Fails the test when the run does not end well, or
/// not within [`RUN_LIMIT`] (then killed).
pub fn follow(client: &Client, up: &mut Command, mut on_poll: impl FnMut(&Seen)) -> Followed {
    // a stream this client did not subscribe to has nothing to receive
    fn subscribed<T>(r: Result<Vec<T>, ClientError>, what: &str) -> Vec<T> {
        match r {
            Err(ClientError::NotSubscribed { .. }) => Vec::new(),
            r => r.unwrap_or_else(|e| panic!("the {what} are received: {e}")),
        }
    }
    let mut child = up.spawn().expect("start dejavu up");
    let output = Drained::start(&mut child);
    let t = Instant::now();
    let mut seen = Seen { pid: child.id() as i32, decisions: Vec::new(), acks: Vec::new() };
    let receive = |seen: &mut Seen| {
        seen.decisions.extend(subscribed(client.closures(), "closures"));
        seen.decisions.extend(subscribed(client.candidates(), "candidates"));
        let acks = subscribed(client.acks(), "acks");
        seen.acks.extend(acks.into_iter().filter(|a| !(a.is_end_of_stream() || a.is_control())));
    };
    loop {
        let _ = client.wait(Duration::from_millis(200));
        receive(&mut seen);
        on_poll(&seen);
        if let Ok(Some(st)) = child.try_wait() {
            // what the mapper published before the run ended
            receive(&mut seen);
            let (stdout, stderr) = output.finish();
            assert!(st.success(), "{up:?} failed: {st}\nstdout:\n{stdout}\nstderr:\n{stderr}");
            return Followed { seen, stdout, stderr };
        }
        if t.elapsed() > RUN_LIMIT {
            let _ = child.kill();
            panic!("{up:?} did not finish within {RUN_LIMIT:?}");
        }
    }
}
