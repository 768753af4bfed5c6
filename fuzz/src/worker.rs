//! The worker: runs inputs `start..end` of a run through one parser in this process, catching
//! panics. Before each input it writes the input to the "current" file (one `pwrite`), so that
//! when the process dies (an allocation refused by the memory cap aborts, a stack overflow, a
//! signal) the supervisor knows exactly which input killed it.
//!
//! Inputs are `start, start + stride, ...` below `end`, so that several workers share one run.
//! Lines on stdout, read by the supervisor: `progress NEXT`, `finding ITER FILE MESSAGE` (FILE
//! is `-` when an input with the same message was saved already), `done NEXT`.

use std::io::Write;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::mutate::{Corpus, generate};
use crate::targets::Target;

/// What the panic hook saw last (message and location).
static LAST_PANIC: Mutex<Option<String>> = Mutex::new(None);

pub struct WorkerArgs {
    pub target: Target,
    pub seed: u64,
    pub start: u64,
    pub stride: u64,
    pub end: u64,
    pub deadline: Instant,
    pub current: PathBuf,
    pub crashes: PathBuf,
}

/// FNV-1a, to name saved inputs by content.
pub fn fnv(bytes: &[u8]) -> u64 {
    bytes
        .iter()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3))
}

/// Layout of the current-input file: iteration (u64 LE), length (u64 LE), the bytes.
pub fn write_current(file: &std::fs::File, iter: u64, input: &[u8], scratch: &mut Vec<u8>) {
    scratch.clear();
    scratch.extend_from_slice(&iter.to_le_bytes());
    scratch.extend_from_slice(&(input.len() as u64).to_le_bytes());
    scratch.extend_from_slice(input);
    // A failed write only loses the attribution of a later crash; the supervisor says so.
    let _ = file.write_all_at(scratch, 0);
}

/// Reads back what [`write_current`] wrote: `(iteration, input)`.
pub fn read_current(path: &Path) -> Option<(u64, Vec<u8>)> {
    let b = std::fs::read(path).ok()?;
    let iter = u64::from_le_bytes(b.get(..8)?.try_into().ok()?);
    let len = usize::try_from(u64::from_le_bytes(b.get(8..16)?.try_into().ok()?)).ok()?;
    Some((iter, b.get(16..16 + len)?.to_vec()))
}

pub fn save(dir: &Path, parser: &str, kind: &str, input: &[u8]) -> PathBuf {
    let p = dir.join(format!("{parser}-{kind}-{:016x}.bin", fnv(input)));
    if let Err(e) = std::fs::write(&p, input) {
        eprintln!("cannot save {}: {e}", p.display());
    }
    p
}

pub fn run(a: WorkerArgs) -> anyhow::Result<()> {
    std::panic::set_hook(Box::new(|info| {
        if let Ok(mut slot) = LAST_PANIC.lock() {
            *slot = Some(info.to_string());
        }
    }));
    let current =
        std::fs::OpenOptions::new().write(true).create(true).truncate(false).open(&a.current)?;
    let corpus =
        Corpus { seeds: &a.target.seeds, tokens: a.target.tokens, max_len: a.target.max_len };
    let name = a.target.parser.name();
    let mut out = std::io::stdout().lock();
    let (mut input, mut scratch) = (Vec::new(), Vec::new());
    let mut last_report = Instant::now();
    let mut seen = std::collections::HashSet::new();
    let mut iter = a.start;
    let mut count = 0u64;
    while iter < a.end {
        count += 1;
        if count.is_multiple_of(64) {
            let now = Instant::now();
            if now >= a.deadline {
                break;
            }
            if now - last_report >= Duration::from_millis(200) {
                writeln!(out, "progress {iter}")?;
                out.flush()?;
                last_report = now;
            }
        }
        generate(&corpus, a.seed, iter, &mut input);
        write_current(&current, iter, &input, &mut scratch);
        let result = std::panic::catch_unwind(|| a.target.run(&input));
        let finding = match result {
            Ok(Ok(())) => None,
            Ok(Err(problem)) => Some(("error", problem)),
            Err(_) => Some((
                "panic",
                LAST_PANIC.lock().ok().and_then(|mut s| s.take()).unwrap_or_else(|| "panic".into()),
            )),
        };
        if let Some((kind, problem)) = finding {
            let one_line = format!("{kind}: {}", problem.replace('\n', " | "));
            let saved = if seen.insert(one_line.clone()) {
                save(&a.crashes, name, kind, &input).display().to_string()
            } else {
                "-".to_owned()
            };
            writeln!(out, "finding {iter} {saved} {one_line}")?;
            out.flush()?;
        }
        iter = iter.saturating_add(a.stride.max(1));
    }
    writeln!(out, "done {iter}")?;
    out.flush()?;
    Ok(())
}
