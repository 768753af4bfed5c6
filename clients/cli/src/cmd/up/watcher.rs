//! The supervisor's view of the mapper's output: a thread subscribed to closures and acks,
//! keeping counters and a bounded window of the most recent closures (memory stays flat however
//! long the run), the highest acknowledged seq (where a restarted ingest resumes) and whether
//! end of stream was acknowledged.

use std::collections::VecDeque;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::{Result, anyhow};
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TryRecvError};
use crossbeam_utils::atomic::AtomicCell;
use dejavu_client::{Client, LoopClosure, Options};
use dejavu_config::Config;

/// Closures kept for the summary.
pub const RECENT_CLOSURES: usize = 32;

/// What the watcher has seen.
#[derive(Default)]
pub struct Progress {
    /// Closures received this run.
    pub closures: u64,
    /// The last [`RECENT_CLOSURES`] of them, oldest first.
    pub recent: VecDeque<LoopClosure>,
    /// Acks received this run (stored or duplicate frames).
    pub acks: u64,
    /// Highest seq the mapper acknowledged in this run (stored, or already in the map).
    pub last_acked: Option<u64>,
    pub end_of_stream: bool,
}

impl Progress {
    fn closure(&mut self, c: LoopClosure) {
        self.closures += 1;
        if self.recent.len() == RECENT_CLOSURES {
            self.recent.pop_front();
        }
        self.recent.push_back(c);
    }
}

/// The watcher thread, which owns its [`Progress`] and hands it back when it ends. The
/// supervisor reads the highest acknowledged seq from an atomic cell and waits for end of stream
/// on a channel; a second channel tells the thread to stop.
pub struct Watcher {
    last_acked: Arc<AtomicCell<Option<u64>>>,
    /// Receives `()` once, when end of stream is acknowledged; disconnected if the thread ended.
    end_of_stream: Receiver<()>,
    seen_end: bool,
    /// Sending (or dropping) stops the thread after one last receive.
    stop: Sender<()>,
    thread: JoinHandle<Result<Progress>>,
}

/// The watcher thread's ends of the channels and the cell.
struct Outlets {
    last_acked: Arc<AtomicCell<Option<u64>>>,
    end_of_stream: Sender<()>,
    stop: Receiver<()>,
}

impl Watcher {
    /// Connects (inside the thread: iceoryx2 ports are not `Send`) and returns once connected.
    pub fn start(cfg: &Config, print_closures: bool) -> Result<Self> {
        let last_acked = Arc::new(AtomicCell::new(None));
        let (eos_tx, end_of_stream) = crossbeam_channel::bounded(1);
        let (stop, stop_rx) = crossbeam_channel::bounded(1);
        let (connected_tx, connected) = crossbeam_channel::bounded::<Result<(), String>>(1);
        let out = Outlets { last_acked: last_acked.clone(), end_of_stream: eos_tx, stop: stop_rx };
        let cfg = cfg.clone();
        let thread = std::thread::spawn(move || -> Result<Progress> {
            let name = format!("dejavu-up-{}", std::process::id());
            let opts = Options { handle_signals: false, ..Options::ALL };
            let client = match Client::connect_with(&cfg.endpoint(), &name, opts) {
                Ok(c) => {
                    let _ = connected_tx.send(Ok(()));
                    c
                }
                Err(e) => {
                    let _ = connected_tx.send(Err(e.to_string()));
                    return Ok(Progress::default());
                }
            };
            watch(&client, &out, print_closures)
        });
        connected
            .recv()
            .map_err(|_| anyhow!("watcher thread ended"))?
            .map_err(|e| anyhow!("connect the closure watcher: {e}"))?;
        Ok(Self { last_acked, end_of_stream, seen_end: false, stop, thread })
    }

    /// The highest seq the mapper acknowledged so far in this run.
    pub fn last_acked(&self) -> Option<u64> {
        self.last_acked.load()
    }

    /// Waits up to `timeout` for the end-of-stream ack; whether it came (`false` at once if the
    /// watcher thread has ended without it).
    pub fn wait_end_of_stream(&mut self, timeout: Duration) -> Result<bool> {
        if !self.seen_end {
            self.seen_end = match self.end_of_stream.recv_timeout(timeout) {
                Ok(()) => true,
                Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => false,
            };
        }
        Ok(self.seen_end)
    }

    /// Stops the thread (after one last receive) and returns what it saw.
    pub fn finish(self) -> Result<Progress> {
        let _ = self.stop.try_send(());
        self.thread.join().map_err(|_| anyhow!("watcher thread panicked"))?
    }
}

fn watch(client: &Client, out: &Outlets, print: bool) -> Result<Progress> {
    let mut p = Progress::default();
    loop {
        let stopping = !matches!(out.stop.try_recv(), Err(TryRecvError::Empty));
        if !stopping {
            client.wait(Duration::from_millis(250))?;
        }
        for c in client.closures()? {
            if print {
                let across = if c.cross_session() {
                    format!(" across sessions {} -> {}", c.query_session, c.match_session)
                } else {
                    String::new()
                };
                println!(
                    "closure: frame {} -> frame {} (distance {:.4}) confidence {:.4} velocity {:.2} length {}{across}",
                    c.query_seq, c.match_seq, c.distance, c.confidence, c.velocity, c.length
                );
            }
            p.closure(c);
        }
        for a in &client.acks()? {
            if a.is_end_of_stream() {
                if !p.end_of_stream {
                    // bounded(1), sent once: never blocks
                    let _ = out.end_of_stream.try_send(());
                }
                p.end_of_stream = true;
            } else if !a.is_control() {
                p.acks += 1;
                p.last_acked = Some(p.last_acked.map_or(a.seq, |s| s.max(a.seq)));
            }
        }
        out.last_acked.store(p.last_acked);
        if stopping {
            return Ok(p);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_recent_window_is_bounded_and_the_count_is_not() {
        let mut p = Progress::default();
        for i in 0..(RECENT_CLOSURES as u64 * 3) {
            p.closure(LoopClosure { query_seq: i, ..LoopClosure::default() });
        }
        assert_eq!(p.closures, RECENT_CLOSURES as u64 * 3);
        assert_eq!(p.recent.len(), RECENT_CLOSURES);
        assert_eq!(p.recent.front().map(|c| c.query_seq), Some(RECENT_CLOSURES as u64 * 2));
        assert_eq!(p.recent.back().map(|c| c.query_seq), Some(RECENT_CLOSURES as u64 * 3 - 1));
    }
}
