//! # dejavu-tests
//!
//! Integration tests across the real dejavu processes (`tests/*.rs`): `dejavu up` starts
//! dejavu-ingest, dejavu-extractor and dejavu-mapper as separate OS processes over iceoryx2, and
//! the tests talk to them with dejavu-client. The binaries must be built first:
//! `cargo build --bins && cargo test -p dejavu-tests`. This library holds the shared helpers:
//! locating the binaries, writing a per-test config with a unique service prefix, running and
//! stopping `dejavu up`, copying the bundled Corridor's images, and the processes of a running
//! pipeline ([`process`]: output drained, services found, held with SIGSTOP).

pub mod faults;
pub mod process;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};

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
        let mut up = self.up();
        let output = Drained::start(&mut up);
        let status = up.wait().expect("wait for dejavu up");
        (status, output.finish().1)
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
