//! The processes of a running pipeline as a test meets them: a `dejavu up` with its output
//! drained ([`Running`]), its services found by name ([`child_of`]), held with SIGSTOP
//! ([`Held`]) or made to stop themselves at their exit ([`StopAtExit`]), so that a test can put
//! a kill at an exact point of the protocol instead of at a moment; one service started alone
//! to refuse its config ([`refusal`]).

use std::ffi::OsStr;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::{Drained, TestPipeline, bin_dir, repo_root, signal};

/// Reads `r` to its end on a thread, line by line, into the returned text.
pub fn drain(r: impl Read + Send + 'static) -> Arc<Mutex<String>> {
    let out = Arc::new(Mutex::new(String::new()));
    let o = out.clone();
    std::thread::spawn(move || {
        let mut r = BufReader::new(r);
        let mut line = String::new();
        while r.read_line(&mut line).is_ok_and(|n| n > 0) {
            o.lock().expect("output lock").push_str(&line);
            line.clear();
        }
    });
    out
}

/// A `dejavu up` whose stdout and stderr are drained by threads (a long run never blocks on a
/// full pipe). Dropping it does not stop it: the [`TestPipeline`]'s drop kills what is left.
pub struct Running {
    pub child: Child,
    stdout: Arc<Mutex<String>>,
    stderr: Arc<Mutex<String>>,
}

impl Running {
    /// Starts `dejavu up` on `p`'s config.
    pub fn start(p: &TestPipeline) -> Self {
        Self::spawn(&mut p.up_command())
    }

    /// Starts `cmd` (a [`TestPipeline::up_command`], perhaps with more environment) with its
    /// output drained.
    pub fn spawn(cmd: &mut Command) -> Self {
        let mut child = cmd.spawn().expect("start dejavu up");
        let stdout = drain(child.stdout.take().expect("stdout piped"));
        let stderr = drain(child.stderr.take().expect("stderr piped"));
        Self { child, stdout, stderr }
    }

    pub fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    /// Its stdout so far.
    pub fn stdout(&self) -> String {
        self.stdout.lock().expect("stdout lock").clone()
    }

    /// Its stderr so far (the services' lines included: `dejavu up` forwards them).
    pub fn stderr(&self) -> String {
        self.stderr.lock().expect("stderr lock").clone()
    }

    /// Its exit status once it has exited (without waiting).
    pub fn exited(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().expect("try_wait for dejavu up")
    }

    /// Kills it and fails the test with `what` and its stderr.
    pub fn give_up(&mut self, what: &str) -> ! {
        let _ = self.child.kill();
        let _ = self.child.wait();
        std::thread::sleep(Duration::from_millis(100));
        panic!("{what}\nstderr of dejavu up:\n{}", self.stderr());
    }

    /// Waits for the exit (at most `limit`, then kills it and fails).
    pub fn wait(&mut self, limit: Duration) -> ExitStatus {
        let t = Instant::now();
        loop {
            if let Some(st) = self.exited() {
                // the drain threads end at end of file
                std::thread::sleep(Duration::from_millis(100));
                return st;
            }
            if t.elapsed() > limit {
                self.give_up(&format!("dejavu up did not exit within {limit:?}"));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits until `cond` holds (polled every 20 ms, given this run); fails naming `what` when
    /// `limit` passes or `dejavu up` exits first.
    pub fn wait_until(&mut self, what: &str, limit: Duration, mut cond: impl FnMut(&Self) -> bool) {
        let t = Instant::now();
        while !cond(self) {
            if let Some(st) = self.exited() {
                self.give_up(&format!("dejavu up exited ({st}) before {what}"));
            }
            if t.elapsed() > limit {
                self.give_up(&format!("not within {limit:?}: {what}"));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The pid of its service `exe` (fails the test when it has none).
    pub fn service(&mut self, exe: &str) -> i32 {
        match child_of(self.pid(), exe) {
            Some(pid) => pid,
            None => self.give_up(&format!("no {exe} child of dejavu up {}", self.pid())),
        }
    }

    /// SIGINT, then its exit status; the run must end cleanly with a summary. Its stdout and
    /// stderr.
    pub fn interrupt(mut self) -> (String, String) {
        signal(self.pid(), libc::SIGINT);
        let st = self.wait(Duration::from_secs(60));
        let (out, err) = (self.stdout(), self.stderr());
        assert!(st.success(), "dejavu up after SIGINT: {st}\nstdout:\n{out}\nstderr:\n{err}");
        assert!(out.contains("dejavu run summary"), "no summary:\n{out}\nstderr:\n{err}");
        (out, err)
    }
}

/// `/proc/<pid>/stat`'s ppid and state of `pid` and its command name (cut to 15 bytes by the
/// kernel: "dejavu-extracto").
fn stat(pid: i32) -> Option<(i32, char, String)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // "pid (comm) state ppid ...": comm may hold spaces, so split after the last ')'
    let (comm, rest) = stat.rsplit_once(')')?;
    let mut rest = rest.split_whitespace();
    let state = rest.next()?.chars().next()?;
    let ppid = rest.next()?.parse().ok()?;
    Some((ppid, state, comm.split_once('(').map_or("", |(_, c)| c).to_owned()))
}

/// The state letter of `pid` (`R`, `S`, `T` stopped, `Z` zombie, ...); `None` when it is gone.
pub fn state(pid: i32) -> Option<char> {
    stat(pid).map(|(_, s, _)| s)
}

/// Whether `pid` still runs (a zombie has ended: only its parent's wait is missing).
pub fn alive(pid: i32) -> bool {
    state(pid).is_some_and(|s| s != 'Z')
}

/// Pids whose parent is `pid`.
pub fn children_of(pid: i32) -> Vec<i32> {
    let Ok(rd) = std::fs::read_dir("/proc") else { return Vec::new() };
    rd.flatten()
        .filter_map(|e| e.file_name().to_str().and_then(|s| s.parse::<i32>().ok()))
        .filter(|&p| stat(p).is_some_and(|(ppid, _, _)| ppid == pid))
        .collect()
}

/// The pid of the child of `parent` running `exe` (a service `dejavu up` started).
pub fn child_of(parent: i32, exe: &str) -> Option<i32> {
    children_of(parent)
        .into_iter()
        .find(|&p| stat(p).is_some_and(|(_, _, comm)| !comm.is_empty() && exe.starts_with(&comm)))
}

/// A process held with SIGSTOP until [`Held::release`] or the drop (SIGCONT): a failing test
/// leaves nothing stopped.
pub struct Held(i32);

impl Held {
    /// Stops `pid`.
    pub fn new(pid: i32) -> Self {
        signal(pid, libc::SIGSTOP);
        Self(pid)
    }

    pub fn pid(&self) -> i32 {
        self.0
    }

    /// Lets it go on.
    pub fn release(self) {}
}

impl Drop for Held {
    fn drop(&mut self) {
        signal(self.0, libc::SIGCONT);
    }
}

/// The environment variable naming the program the [`StopAtExit`] library stops.
pub const STOP_AT_EXIT_VAR: &str = "DEJAVU_TEST_STOP_AT_EXIT";

/// A hold no signal from outside can give: the process stops *itself* (SIGSTOP) at its exit,
/// after `main` returned, so everything it did is done (every message sent) and it is still
/// alive; a SIGKILL then ends it "killed by signal 9" where it would have exited 0. It is an
/// `LD_PRELOAD` library, built with `cc`, whose destructor (run by `exit`) raises SIGSTOP in the
/// program named by [`STOP_AT_EXIT_VAR`] and does nothing in any other.
pub struct StopAtExit {
    library: PathBuf,
}

impl StopAtExit {
    /// Builds the library into `dir` (fails the test without a C compiler).
    pub fn build(dir: &Path) -> Self {
        let src = dir.join("stop_at_exit.c");
        let library = dir.join("libstop_at_exit.so");
        std::fs::write(
            &src,
            r#"#define _GNU_SOURCE
#include <errno.h>
#include <signal.h>
#include <stdlib.h>
#include <string.h>

__attribute__((destructor)) static void stop_at_exit(void) {
    const char *who = getenv("DEJAVU_TEST_STOP_AT_EXIT");
    if (who != NULL && strcmp(who, program_invocation_short_name) == 0) {
        raise(SIGSTOP);
    }
}
"#,
        )
        .expect("write the stop-at-exit library's source into the test folder");
        let out = Command::new("cc")
            .args(["-shared", "-fPIC", "-O1", "-o"])
            .arg(&library)
            .arg(&src)
            .output()
            .expect("run cc (a C compiler builds the stop-at-exit library)");
        assert!(
            out.status.success(),
            "cc {}: {}\n{}",
            src.display(),
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        Self { library }
    }

    /// `cmd` with the library preloaded, stopping `program` (a file name, `dejavu-extractor`)
    /// at its exit; every process `cmd` starts inherits it.
    pub fn apply<'c>(&self, cmd: &'c mut Command, program: impl AsRef<OsStr>) -> &'c mut Command {
        cmd.env("LD_PRELOAD", &self.library).env(STOP_AT_EXIT_VAR, program)
    }
}

/// Runs the service binary `service` (`dejavu-extractor`) alone on `config`, expecting it to
/// refuse at start-up: its exit code and stderr (killed and failed after 120 s: a refusal that
/// never comes).
pub fn refusal(service: &str, config: &Path) -> (Option<i32>, String) {
    let mut child = Command::new(bin_dir().join(service))
        .arg("--config")
        .arg(config)
        .env("DEJAVU_MODELS", repo_root().join("models"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| format!("{service}: {e}"))
        .expect("start the service binary");
    let output = Drained::start(&mut child);
    let t = Instant::now();
    let st = loop {
        if let Some(st) = child.try_wait().expect("try_wait") {
            break st;
        }
        if t.elapsed() > Duration::from_secs(120) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{service} did not refuse within 120 s:\n{}", output.finish().1);
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    (st.code(), output.finish().1)
}
