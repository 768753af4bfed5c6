//! What the mapper's answer to one `query_seq` costs in its own process, part by part, on a
//! map file a pipeline wrote (scripts/bench-python-client.sh runs it beside the round trips):
//!
//! ```sh
//! mapper_parts MAP_FILE SEQ COUNT [EXCLUDE_WINDOW]
//! ```
//!
//! The map is opened as the mapper opens it (dejavu-index `DurableMap::open_indexed`, the
//! default index options; on a copy, since the file is locked while open) and each part is
//! timed `COUNT` times after 20 warm-up calls:
//!
//! - `knn_by_seq(SEQ, 5)` called as the mapper calls it: from a thread outside rayon's global
//!   pool (all CPUs, `mapper.threads = 0`), which hands the search's tasks to the pool and
//!   sleeps until they are done; then with a pool of one thread (`mapper.threads = 1`);
//! - the same search called from inside the pool (the caller is one of the pool's threads and
//!   runs tasks itself), and on one thread with no pool at all;
//! - `StageHistograms::summaries()` over histograms that hold a Corridor run's stages: what the
//!   mapper builds for the answer to a Stats query (not for a search's).

mod support;

use std::path::{Path, PathBuf};

use dejavu_index::{DurableMap, FlushPolicy, IndexOptions, MapFile, MapFormat};
use dejavu_telemetry::{Stage, now_ns};
use support::{corridor_histograms, percentiles};

type Error = Box<dyn std::error::Error + Send + Sync>;

/// `f` timed `n` times after 20 warm-up calls, ns.
fn time(n: usize, mut f: impl FnMut() -> Result<(), Error>) -> Result<Vec<u64>, Error> {
    for _ in 0..20 {
        f()?;
    }
    let mut ns = Vec::with_capacity(n);
    for _ in 0..n {
        let t = now_ns();
        f()?;
        ns.push(now_ns() - t);
    }
    Ok(ns)
}

/// Opens a copy of `path` as the mapper opens its map file.
fn open_copy(path: &Path) -> Result<DurableMap, Error> {
    let copy = std::env::temp_dir().join(format!("dejavu-mapper-parts-{}.djm", std::process::id()));
    std::fs::copy(path, &copy)
        .map_err(|e| format!("copy {} to {}: {e}", path.display(), copy.display()))?;
    let (spec, format, _) = MapFile::read_header_info(&copy)?;
    let want = MapFormat { precision: format.precision, ..format };
    let opened =
        DurableMap::open_indexed(&copy, &spec, &want, FlushPolicy::Never, IndexOptions::default());
    // the map is in memory once open; the copy is not needed
    let _ = std::fs::remove_file(&copy);
    let _ = std::fs::remove_file(dejavu_index::index_path(&copy));
    Ok(opened?.0)
}

fn main() -> Result<(), Error> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (file, seq, n, window) = match args.as_slice() {
        [f, s, n] => (f, s, n, "0"),
        [f, s, n, w] => (f, s, n, w.as_str()),
        _ => return Err("usage: mapper_parts MAP_FILE SEQ COUNT [EXCLUDE_WINDOW]".into()),
    };
    let seq: u64 = seq.parse().map_err(|e| format!("SEQ '{seq}': {e}"))?;
    let n: usize = n.parse().map_err(|e| format!("COUNT '{n}': {e}"))?;
    let window: u64 = window.parse().map_err(|e| format!("EXCLUDE_WINDOW '{window}': {e}"))?;
    if n == 0 {
        return Err("COUNT must be at least 1".into());
    }
    let dm = open_copy(&PathBuf::from(file))?;
    let map = dm.map();
    println!(
        "map {file}: {} frames of dim {}, {} search; knn_by_seq({seq}, k=5, exclude {window}) x {n}:",
        map.len(),
        map.dim(),
        if map.is_approximate() { "approximate" } else { "exact" }
    );
    let knn = || -> Result<(), Error> {
        std::hint::black_box(map.knn_by_seq(seq, 5, window)?);
        Ok(())
    };
    let cpus = std::thread::available_parallelism().map_or(1, |c| c.get());
    let all = rayon::ThreadPoolBuilder::new().num_threads(cpus).build()?;
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let none = rayon::ThreadPoolBuilder::new().num_threads(1).use_current_thread().build()?;
    let rows: [(String, Vec<u64>); 5] = [
        (
            format!("  caller outside a pool of {cpus} (the mapper, threads = 0):"),
            time(n, || all.install(knn))?,
        ),
        (
            "  caller outside a pool of 1 (the mapper, threads = 1):".into(),
            time(n, || one.install(knn))?,
        ),
        (format!("  caller inside the pool of {cpus}:"), all.install(|| time(n, knn))?),
        ("  caller inside a pool of 1:".into(), one.install(|| time(n, knn))?),
        ("  on the calling thread, no other thread:".into(), none.install(|| time(n, knn))?),
    ];
    for (what, mut ns) in rows {
        println!("{what:58} {}", percentiles(&mut ns));
    }
    let mut h = corridor_histograms(10_000);
    let mut ns = time(n, || {
        std::hint::black_box(h.summaries());
        h.record_ns(Stage::Search, 150_000);
        Ok(())
    })?;
    println!(
        "StageHistograms::summaries() over a Corridor run's 10 stages x {n}: {}",
        percentiles(&mut ns)
    );
    Ok(())
}
