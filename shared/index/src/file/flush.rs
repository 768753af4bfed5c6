//! When appended records reach stable storage: the [`FlushPolicy`] and, for
//! [`FlushPolicy::Interval`], the background thread that syncs the file.

use std::fmt;
use std::fs::File;
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// When appended records are forced to stable storage (fsync). Every policy writes each record
/// to the OS (one `write`) before `append` returns, so an acknowledged record always survives a
/// crash of the process; the policies differ in what survives a power loss or kernel crash.
/// See `docs/MAPFILE.md` for the exact guarantees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum FlushPolicy {
    /// fsync (`fdatasync`) every record before `append` returns. Text form `every_record`.
    EveryRecord,
    /// fsync after every N-th record (N >= 1). Text form `every_n:N`.
    EveryN(u32),
    /// fsync, from a background thread, at most this long after a record was appended. Text form `interval:MSms`.
    Interval(Duration),
    /// Never fsync while running (the OS writes back when it decides); fsync on close. Text form `never`.
    Never,
}

impl fmt::Display for FlushPolicy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::EveryRecord => write!(f, "every_record"),
            Self::EveryN(n) => write!(f, "every_n:{n}"),
            Self::Interval(d) => write!(f, "interval:{}ms", d.as_millis()),
            Self::Never => write!(f, "never"),
        }
    }
}

/// A flush policy text that could not be parsed.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error(
    "invalid flush policy {text:?}: expected every_record, every_n:N (N >= 1), interval:MSms (MS >= 1) or never"
)]
pub struct FlushPolicyParseError {
    /// The rejected text.
    pub text: String,
}

impl FromStr for FlushPolicy {
    type Err = FlushPolicyParseError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = || FlushPolicyParseError { text: s.to_owned() };
        let t = s.trim();
        match t {
            "every_record" => return Ok(Self::EveryRecord),
            "never" => return Ok(Self::Never),
            _ => {}
        }
        if let Some(n) = t.strip_prefix("every_n:") {
            let n: u32 = n.trim().parse().map_err(|_| err())?;
            return if n == 0 { Err(err()) } else { Ok(Self::EveryN(n)) };
        }
        if let Some(ms) = t.strip_prefix("interval:") {
            let ms = ms.trim();
            let ms = ms.strip_suffix("ms").unwrap_or(ms).trim();
            let ms: u64 = ms.parse().map_err(|_| err())?;
            return if ms == 0 {
                Err(err())
            } else {
                Ok(Self::Interval(Duration::from_millis(ms)))
            };
        }
        Err(err())
    }
}

impl TryFrom<String> for FlushPolicy {
    type Error = FlushPolicyParseError;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<FlushPolicy> for String {
    fn from(p: FlushPolicy) -> String {
        p.to_string()
    }
}

/// Shared state of the interval flusher thread.
pub(super) struct Flusher {
    stop: Option<mpsc::Sender<()>>,
    thread: Option<JoinHandle<()>>,
    dirty: Arc<AtomicBool>,
    error: Arc<Mutex<Option<String>>>,
}

impl Flusher {
    /// Starts the thread: every `every` it syncs `file` if a record was appended since.
    pub(super) fn start(file: File, every: Duration) -> Self {
        let (stop, rx) = mpsc::channel::<()>();
        let dirty = Arc::new(AtomicBool::new(false));
        let error = Arc::new(Mutex::new(None));
        let (d, e) = (dirty.clone(), error.clone());
        let thread = std::thread::Builder::new()
            .name("map-flush".into())
            .spawn(move || {
                // Wakes every `every`; any message or a dropped sender means stop.
                while let Err(RecvTimeoutError::Timeout) = rx.recv_timeout(every) {
                    if d.swap(false, Ordering::AcqRel)
                        && let Err(err) = file.sync_data()
                        && let Ok(mut slot) = e.lock()
                    {
                        *slot = Some(err.to_string());
                    }
                }
            })
            .ok();
        Self { stop: Some(stop), thread, dirty, error }
    }

    /// Records that a record was appended since the last sync.
    pub(super) fn mark_dirty(&self) {
        self.dirty.store(true, Ordering::Release);
    }

    /// The message of a failed background sync since the last call, if any.
    pub(super) fn take_error(&self) -> Option<String> {
        self.error.lock().ok().and_then(|mut slot| slot.take())
    }
}

impl Drop for Flusher {
    fn drop(&mut self) {
        self.stop.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
