//! The supervisor: runs workers (this same binary, `worker` mode) as child processes, reads
//! their progress, and turns a worker's death (abort on a refused allocation, stack overflow,
//! signal) or silence (a hang) into a finding with the input that caused it, then restarts the
//! worker after that input.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::targets::Parser;
use crate::worker::{read_current, save};

pub struct RunArgs {
    pub parser: Parser,
    pub seconds: f64,
    pub max_inputs: u64,
    pub seed: u64,
    pub jobs: u64,
    pub out: PathBuf,
    pub mem_mb: u64,
    pub hang_s: u64,
}

/// One finding: what kind, at which input, where the input was saved, the message.
#[derive(Clone, Debug)]
pub struct Finding {
    pub kind: String,
    pub iter: u64,
    pub saved: String,
    pub message: String,
}

pub struct Summary {
    pub parser: Parser,
    pub inputs: u64,
    pub seconds: f64,
    pub findings: Vec<Finding>,
    pub restarts: u64,
}

impl Summary {
    pub fn print(&self, seed: u64, jobs: u64) {
        let mut kinds: BTreeMap<&str, usize> = BTreeMap::new();
        for f in &self.findings {
            *kinds.entry(f.kind.as_str()).or_default() += 1;
        }
        let by_kind: Vec<String> = kinds.iter().map(|(k, n)| format!("{n} {k}")).collect();
        println!(
            "{}: {} inputs in {:.1} s ({:.0} exec/s, {jobs} worker(s), seed {seed}), {} findings{}",
            self.parser.name(),
            self.inputs,
            self.seconds,
            self.inputs as f64 / self.seconds.max(1e-9),
            self.findings.len(),
            if by_kind.is_empty() { String::new() } else { format!(" ({})", by_kind.join(", ")) },
        );
        let mut shown = std::collections::HashSet::new();
        for f in &self.findings {
            if shown.insert(f.message.clone()) {
                println!("  {} at input {}: {} [{}]", f.kind, f.iter, f.message, f.saved);
            }
        }
    }
}

struct JobResult {
    executed: u64,
    findings: Vec<Finding>,
    restarts: u64,
}

pub fn run(a: &RunArgs) -> anyhow::Result<Summary> {
    let crashes = a.out.join("crashes");
    std::fs::create_dir_all(&crashes)?;
    let started = Instant::now();
    let deadline = started + Duration::from_secs_f64(a.seconds);
    let jobs = a.jobs.max(1);
    let results: Vec<anyhow::Result<JobResult>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..jobs)
            .map(|j| {
                let crashes = crashes.clone();
                s.spawn(move || job(a, j, jobs, deadline, &crashes))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join().unwrap_or_else(|_| Err(anyhow::anyhow!("supervisor thread panicked")))
            })
            .collect()
    });
    let mut summary = Summary {
        parser: a.parser,
        inputs: 0,
        seconds: started.elapsed().as_secs_f64(),
        findings: Vec::new(),
        restarts: 0,
    };
    for r in results {
        let r = r?;
        summary.inputs += r.executed;
        summary.findings.extend(r.findings);
        summary.restarts += r.restarts;
    }
    Ok(summary)
}

enum Line {
    Progress,
    Finding(Finding),
    Done(u64),
}

fn parse_line(line: &str) -> Option<Line> {
    let mut it = line.splitn(4, ' ');
    match (it.next()?, it.next()?.parse::<u64>().ok()?) {
        ("progress", _) => Some(Line::Progress),
        ("done", n) => Some(Line::Done(n)),
        ("finding", iter) => {
            let saved = it.next()?.to_owned();
            let rest = it.next().unwrap_or_default();
            let (kind, message) = rest.split_once(": ").unwrap_or(("panic", rest));
            Some(Line::Finding(Finding {
                kind: kind.to_owned(),
                iter,
                saved,
                message: message.to_owned(),
            }))
        }
        _ => None,
    }
}

/// Worker `j` of `jobs`: inputs `j, j + jobs, ...`, restarted after each death.
fn job(
    a: &RunArgs,
    j: u64,
    jobs: u64,
    deadline: Instant,
    crashes: &Path,
) -> anyhow::Result<JobResult> {
    let exe = std::env::current_exe()?;
    let current = a.out.join(format!("current-{}-{j}.bin", a.parser.name()));
    let end = a.max_inputs;
    let mut next = j;
    let mut findings = Vec::new();
    let mut restarts = 0u64;
    while next < end && Instant::now() < deadline {
        let left_ms = deadline.saturating_duration_since(Instant::now()).as_millis();
        // a stale file from an earlier worker must never be blamed for this one's death
        let _ = std::fs::remove_file(&current);
        let mut child = Command::new(&exe)
            .arg("worker")
            .arg(a.parser.name())
            .args(["--seed", &a.seed.to_string()])
            .args(["--start", &next.to_string()])
            .args(["--stride", &jobs.to_string()])
            .args(["--end", &end.to_string()])
            .args(["--deadline-ms", &left_ms.to_string()])
            .args(["--mem-mb", &a.mem_mb.to_string()])
            .arg("--current")
            .arg(&current)
            .arg("--crashes")
            .arg(crashes)
            .env("RUST_BACKTRACE", "0")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()?;
        let stderr_tail = collect_stderr(&mut child);
        let (tx, rx) = mpsc::channel();
        if let Some(out) = child.stdout.take() {
            std::thread::spawn(move || {
                for line in BufReader::new(out).lines().map_while(Result::ok) {
                    if tx.send(line).is_err() {
                        break;
                    }
                }
            });
        }
        let mut done = None;
        let mut hung = false;
        loop {
            match rx.recv_timeout(Duration::from_secs(a.hang_s.max(1))) {
                Ok(line) => match parse_line(&line) {
                    // progress only proves the worker alive; where it died comes from the
                    // current-input file
                    Some(Line::Progress) | None => {}
                    Some(Line::Done(n)) => done = Some(n),
                    Some(Line::Finding(f)) => findings.push(f),
                },
                Err(RecvTimeoutError::Disconnected) => break,
                Err(RecvTimeoutError::Timeout) => {
                    hung = true;
                    let _ = child.kill();
                    break;
                }
            }
        }
        let status = child.wait()?;
        if let Some(n) = done {
            next = n;
            break;
        }
        restarts += 1;
        // The worker died or hung: the current file holds the input it was running.
        let Some((iter, input)) = read_current(&current) else {
            anyhow::bail!(
                "worker {j} of {} exited ({status}) without a readable {}; stderr: {}",
                a.parser.name(),
                current.display(),
                tail(&stderr_tail)
            );
        };
        let kind = if hung { "hang" } else { "crash" };
        let saved = save(crashes, a.parser.name(), kind, &input);
        let message = if hung {
            format!("no progress for {} s", a.hang_s)
        } else {
            format!("worker died ({status}): {}", tail(&stderr_tail))
        };
        findings.push(Finding {
            kind: kind.into(),
            iter,
            saved: saved.display().to_string(),
            message,
        });
        next = iter + jobs;
    }
    let executed = if next > j { (next - j).div_ceil(jobs) } else { 0 };
    Ok(JobResult { executed, findings, restarts })
}

fn collect_stderr(child: &mut Child) -> Arc<Mutex<Vec<u8>>> {
    let buf = Arc::new(Mutex::new(Vec::new()));
    if let Some(mut err) = child.stderr.take() {
        let b = buf.clone();
        std::thread::spawn(move || {
            let mut chunk = [0u8; 4096];
            while let Ok(n) = err.read(&mut chunk) {
                if n == 0 {
                    break;
                }
                if let Ok(mut v) = b.lock() {
                    v.extend_from_slice(chunk.get(..n).unwrap_or_default());
                    let excess = v.len().saturating_sub(8192);
                    v.drain(..excess);
                }
            }
        });
    }
    buf
}

/// The last non-empty line the worker wrote on stderr (after a short wait for the pipe).
fn tail(buf: &Arc<Mutex<Vec<u8>>>) -> String {
    std::thread::sleep(Duration::from_millis(50));
    let text = buf.lock().map(|v| String::from_utf8_lossy(&v).into_owned()).unwrap_or_default();
    text.lines()
        .rev()
        .find(|l| !l.trim().is_empty() && !l.contains("backtrace"))
        .unwrap_or("(nothing on stderr)")
        .to_owned()
}
