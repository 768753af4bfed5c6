//! The supervisor's view of the mapper's output: a thread subscribed to closures and acks,
//! keeping counters and a bounded window of the most recent closures (memory stays flat however
//! long the run), the highest acknowledged seq (where a restarted ingest resumes) and whether
//! end of stream was acknowledged.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::{Result, anyhow};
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

type Shared = Arc<(Mutex<Progress>, Condvar)>;

/// The watcher thread and what it shares.
pub struct Watcher {
    shared: Shared,
    stop: Arc<AtomicBool>,
    thread: JoinHandle<Result<()>>,
}

impl Watcher {
    /// Connects (inside the thread: iceoryx2 ports are not `Send`) and returns once connected.
    pub fn start(cfg: &Config, print_closures: bool) -> Result<Self> {
        let shared: Shared = Arc::default();
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = std::sync::mpsc::channel::<Result<(), String>>();
        let (cfg, s2, stop2) = (cfg.clone(), shared.clone(), stop.clone());
        let thread = std::thread::spawn(move || -> Result<()> {
            let name = format!("dejavu-up-{}", std::process::id());
            let opts = Options { handle_signals: false, ..Options::ALL };
            let client = match Client::connect_with(&cfg.endpoint(), &name, opts) {
                Ok(c) => {
                    let _ = tx.send(Ok(()));
                    c
                }
                Err(e) => {
                    let _ = tx.send(Err(e.to_string()));
                    return Ok(());
                }
            };
            watch(&client, &s2, &stop2, print_closures)
        });
        rx.recv()
            .map_err(|_| anyhow!("watcher thread ended"))?
            .map_err(|e| anyhow!("connect the closure watcher: {e}"))?;
        Ok(Self { shared, stop, thread })
    }

    fn lock(&self) -> Result<MutexGuard<'_, Progress>> {
        self.shared.0.lock().map_err(|_| anyhow!("watcher lock poisoned"))
    }

    pub fn last_acked(&self) -> Result<Option<u64>> {
        Ok(self.lock()?.last_acked)
    }

    /// Waits up to `timeout` for the end-of-stream ack; whether it came.
    pub fn wait_end_of_stream(&self, timeout: Duration) -> Result<bool> {
        let (m, cv) = &*self.shared;
        let g = m.lock().map_err(|_| anyhow!("watcher lock poisoned"))?;
        let (g, _) = cv
            .wait_timeout_while(g, timeout, |p| !p.end_of_stream)
            .map_err(|_| anyhow!("watcher lock poisoned"))?;
        Ok(g.end_of_stream)
    }

    /// Stops the thread (after one last receive) and returns what it saw.
    pub fn finish(self) -> Result<Progress> {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.join().map_err(|_| anyhow!("watcher thread panicked"))??;
        let mut g = self.shared.0.lock().map_err(|_| anyhow!("watcher lock poisoned"))?;
        Ok(std::mem::take(&mut *g))
    }
}

fn watch(client: &Client, shared: &Shared, stop: &AtomicBool, print: bool) -> Result<()> {
    loop {
        let stopping = stop.load(Ordering::Relaxed);
        if !stopping {
            client.wait(Duration::from_millis(250))?;
        }
        let cs = client.closures()?;
        let acks = client.acks()?;
        let (m, cv) = &**shared;
        let mut g = m.lock().map_err(|_| anyhow!("watcher lock poisoned"))?;
        for c in cs {
            if print {
                println!(
                    "closure: frame {} -> frame {} (distance {:.4}) confidence {:.4} velocity {:.2} length {}",
                    c.query_seq, c.match_seq, c.distance, c.confidence, c.velocity, c.length
                );
            }
            g.closure(c);
        }
        for a in &acks {
            if a.is_end_of_stream() {
                g.end_of_stream = true;
            } else if !a.is_control() {
                g.acks += 1;
                g.last_acked = Some(g.last_acked.map_or(a.seq, |s| s.max(a.seq)));
            }
        }
        cv.notify_all();
        if stopping {
            return Ok(());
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
