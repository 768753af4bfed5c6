//! One supervised service process (dejavu-ingest, -extractor or -mapper).
//!
//! Each child is started with the supervisor's death signal (`PR_SET_PDEATHSIG` = SIGTERM, set
//! in the child between fork and exec, then a check that the parent did not die before it was
//! set), so a killed `dejavu up` takes its services with it. The signal follows the *thread*
//! that spawned the child: every spawn runs on the supervising thread, which lives as long as
//! the supervisor. The child also inherits the pipeline's prefix lock
//! ([`super::lock::PrefixLock`]): the lock is free only once every process of the pipeline is
//! gone. Its stderr is forwarded line by line to the supervisor's, and its last line is kept
//! for the report of a permanent error ([`dejavu_protocol::EXIT_PERMANENT`]).

use std::io::{BufRead, BufReader, Write};
use std::os::fd::RawFd;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};

/// How a service process ended.
#[derive(Debug)]
pub enum Exit {
    /// Status 0.
    Success,
    /// [`dejavu_protocol::EXIT_PERMANENT`]: no restart can help; its last stderr line.
    Permanent(String),
    /// Anything else (a failure status, a signal): restartable; the status and last line.
    Crash { status: String, last_line: String },
}

/// A service binary and its current process.
pub struct Service {
    pub name: &'static str,
    exe: PathBuf,
    child: Option<Child>,
    forwarder: Option<JoinHandle<()>>,
    last_line: Arc<Mutex<String>>,
    pub restarts: u32,
    pub consecutive: u32,
    pub finished: bool,
}

impl Service {
    /// The binary `name` beside the running `dejavu` executable (`target/<profile>/`).
    pub fn new(name: &'static str) -> Result<Self> {
        let exe = std::env::current_exe().context("locate the dejavu executable")?;
        let dir = exe.parent().ok_or_else(|| anyhow!("{} has no folder", exe.display()))?;
        let p = dir.join(name);
        if !p.is_file() {
            bail!(
                "{} not found beside {} (build the services: cargo build --bins)",
                p.display(),
                exe.display()
            );
        }
        Ok(Self {
            name,
            exe: p,
            child: None,
            forwarder: None,
            last_line: Arc::default(),
            restarts: 0,
            consecutive: 0,
            finished: false,
        })
    }

    pub fn running(&self) -> bool {
        self.child.is_some()
    }

    /// Starts the service with `--config config` and `extra`; `lock_fd` stays open in it.
    pub fn spawn(&mut self, config: &Path, extra: &[String], lock_fd: RawFd) -> Result<()> {
        let parent = std::process::id() as libc::pid_t;
        let mut cmd = Command::new(&self.exe);
        cmd.arg("--config").arg(config).args(extra).stderr(Stdio::piped());
        // SAFETY: the closure runs in the forked child before exec; it calls only
        // async-signal-safe functions (prctl, getppid, fcntl) and allocates nothing (the errors
        // are raw OS errors).
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong, 0, 0, 0) != 0
                {
                    return Err(std::io::Error::last_os_error());
                }
                // the supervisor died before the death signal was armed
                if libc::getppid() != parent {
                    return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
                }
                // the prefix lock stays held while any service of the pipeline lives
                if libc::fcntl(lock_fd, libc::F_SETFD, 0) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let mut child = cmd.spawn().with_context(|| format!("start {}", self.exe.display()))?;
        if let Ok(mut l) = self.last_line.lock() {
            l.clear();
        }
        self.forwarder = child.stderr.take().map(|err| {
            let last = self.last_line.clone();
            std::thread::spawn(move || forward(err, &last))
        });
        self.child = Some(child);
        Ok(())
    }

    /// `Some(exit)` when the process has ended (then it is no longer running).
    pub fn poll(&mut self) -> Option<Exit> {
        let status = self.child.as_mut()?.try_wait().ok()??;
        self.child = None;
        Some(self.exit(status))
    }

    fn exit(&mut self, status: ExitStatus) -> Exit {
        // the child is gone: its stderr reaches end of file, the last line is complete
        if let Some(f) = self.forwarder.take() {
            let _ = f.join();
        }
        let last_line = self.last_line.lock().map(|l| l.clone()).unwrap_or_default();
        match (status.code(), status.signal()) {
            (Some(0), _) => Exit::Success,
            (Some(c), _) if c == i32::from(dejavu_protocol::EXIT_PERMANENT) => {
                Exit::Permanent(last_line)
            }
            (Some(c), _) => Exit::Crash { status: format!("exit status {c}"), last_line },
            (None, Some(s)) => Exit::Crash { status: format!("killed by signal {s}"), last_line },
            (None, None) => Exit::Crash { status: format!("{status}"), last_line },
        }
    }

    /// SIGTERM, then SIGKILL after 5 s.
    pub fn stop(&mut self) {
        let Some(mut c) = self.child.take() else { return };
        // SAFETY: kill(2) on our own child's pid, which has not been reaped yet.
        unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGTERM) };
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(5) {
            if let Ok(Some(_)) = c.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        if !matches!(c.try_wait(), Ok(Some(_))) {
            let _ = c.kill();
            let _ = c.wait();
        }
        if let Some(f) = self.forwarder.take() {
            let _ = f.join();
        }
    }
}

/// Copies the child's stderr to ours line by line; keeps the last non-empty line (colours
/// removed).
fn forward(err: impl std::io::Read, last: &Mutex<String>) {
    let mut r = BufReader::new(err);
    let mut buf = Vec::new();
    loop {
        buf.clear();
        match r.read_until(b'\n', &mut buf) {
            Ok(0) | Err(_) => return,
            Ok(_) => {}
        }
        let _ = std::io::stderr().lock().write_all(&buf);
        let line = strip_ansi(String::from_utf8_lossy(&buf).trim());
        if !line.is_empty()
            && let Ok(mut l) = last.lock()
        {
            *l = line;
        }
    }
}

/// `text` without ANSI escape sequences (ESC [ ... final byte).
pub fn strip_ansi(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            if chars.next() == Some('[') {
                for d in chars.by_ref() {
                    if ('@'..='~').contains(&d) {
                        break;
                    }
                }
            }
            continue;
        }
        out.push(c);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colours_are_removed_from_the_reported_line() {
        assert_eq!(
            strip_ansi("\u{1b}[31mERROR\u{1b}[0m [ingest] source.folders: x not found"),
            "ERROR [ingest] source.folders: x not found"
        );
        assert_eq!(strip_ansi("plain"), "plain");
    }

    #[test]
    fn the_last_non_empty_line_is_kept() {
        let last = Mutex::new(String::new());
        forward(&b"first\nthe error\n\n"[..], &last);
        assert_eq!(*last.lock().expect("lock"), "the error");
    }
}
