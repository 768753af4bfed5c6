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
//! - the screen's dot product of an f32 query with a row's 8-bit codes over every row (what
//!   dejavu-index's `code_dot` computes on a CPU without AVX-512: its portable loop, copied
//!   here as it is), beside a portable loop the compiler vectorises and an AVX2 + FMA one, on
//!   random codes of the map's shape;
//! - `StageHistograms::summaries()` over histograms that hold a Corridor run's stages: what the
//!   mapper builds for every reply's statistics.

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
    dot_kernels(map.len(), map.dim(), n.min(200))?;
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

/// A dot product of a query with one row's codes.
type Kernel = Box<dyn Fn(&[f32], &[u8]) -> f64>;

/// Values summed in f32 before the running total goes to f64 (dejavu-index's `DOT_BLOCK`).
const DOT_BLOCK: usize = 1024;

/// dejavu-index's `code_dot` without AVX-512, as it is: the f32 accumulator array indexed by
/// `i % 16` stays in memory, so each product waits for the previous add to the same slot.
fn dot_index_portable(q: &[f32], u: &[u8]) -> f64 {
    q.chunks(DOT_BLOCK)
        .zip(u.chunks(DOT_BLOCK))
        .map(|(qb, ub)| {
            let mut acc = [0.0f32; 16];
            for (i, (&x, &c)) in qb.iter().zip(ub).enumerate() {
                if let Some(a) = acc.get_mut(i % 16) {
                    *a += x * f32::from(c);
                }
            }
            acc.iter().map(|&a| f64::from(a)).sum::<f64>()
        })
        .sum()
}

/// The same sums, 16 lanes per step over exact chunks: the compiler keeps the lanes in
/// registers and vectorises them (SSE2 in a baseline x86-64 build).
fn dot_lanes(q: &[f32], u: &[u8]) -> f64 {
    q.chunks(DOT_BLOCK)
        .zip(u.chunks(DOT_BLOCK))
        .map(|(qb, ub)| {
            let mut acc = [0.0f32; 16];
            let (qc, uc) = (qb.chunks_exact(16), ub.chunks_exact(16));
            let tail: f64 = qc
                .remainder()
                .iter()
                .zip(uc.remainder())
                .map(|(&x, &c)| f64::from(x) * f64::from(c))
                .sum();
            for (x, c) in qc.zip(uc) {
                for j in 0..16 {
                    acc[j] += x[j] * f32::from(c[j]);
                }
            }
            acc.iter().map(|&a| f64::from(a)).sum::<f64>() + tail
        })
        .sum()
}

/// AVX2 + FMA: 8 codes widened to f32 per step, four independent accumulators.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2(q: &[f32], u: &[u8]) -> f64 {
    use std::arch::x86_64::*;
    let n = q.len().min(u.len());
    let (qp, up) = (q.as_ptr(), u.as_ptr());
    let mut total = 0.0f64;
    let mut start = 0;
    while start < n {
        let end = (start + DOT_BLOCK).min(n);
        let mut acc = [_mm256_setzero_ps(); 4];
        let mut l = start;
        while l + 32 <= end {
            _mm_prefetch::<_MM_HINT_T0>(up.wrapping_add(l + 2048).cast());
            for (j, a) in acc.iter_mut().enumerate() {
                let off = l + 8 * j;
                // SAFETY: off + 8 <= l + 32 <= end <= n, the length of both slices.
                let (c, x) =
                    unsafe { (_mm_loadl_epi64(up.add(off).cast()), _mm256_loadu_ps(qp.add(off))) };
                *a = _mm256_fmadd_ps(x, _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(c)), *a);
            }
            l += 32;
        }
        let s = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
        let s = _mm_add_ps(_mm256_castps256_ps128(s), _mm256_extractf128_ps::<1>(s));
        let mut lanes = [0.0f32; 4];
        // SAFETY: four f32 into a four-f32 array.
        unsafe { _mm_storeu_ps(lanes.as_mut_ptr(), s) };
        total += lanes.iter().map(|&v| f64::from(v)).sum::<f64>();
        total += q[l..end]
            .iter()
            .zip(&u[l..end])
            .map(|(&x, &c)| f64::from(x) * f64::from(c))
            .sum::<f64>();
        start = end;
    }
    total
}

/// Each dot kernel over `rows` random code rows of `dim` values (one pass over the map's
/// codes, as the screen makes for one query), timed `n` times; the largest relative
/// difference of the sums from the kernel copied from dejavu-index.
fn dot_kernels(rows: usize, dim: usize, n: usize) -> Result<(), Error> {
    let mut x: u64 = 0x2545_f491_4f6c_dd1d;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    let q: Vec<f32> =
        (0..dim).map(|_| (next() % 1000) as f32 / 1000.0 / (dim as f32).sqrt()).collect();
    let codes: Vec<u8> = (0..rows * dim).map(|_| next() as u8).collect();
    let pass = |f: &dyn Fn(&[f32], &[u8]) -> f64| -> Vec<f64> {
        codes.chunks_exact(dim).map(|u| f(&q, u)).collect()
    };
    let want = pass(&dot_index_portable);
    println!("the screen's dot product over {rows} rows of {dim} 8-bit codes (random) x {n}:");
    let mut kernels: Vec<(&str, Kernel)> = vec![
        ("dejavu-index's portable loop (this CPU has no AVX-512)", Box::new(dot_index_portable)),
        ("16 lanes over exact chunks (vectorised by the compiler)", Box::new(dot_lanes)),
    ];
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        // SAFETY: AVX2 and FMA were detected just above.
        kernels.push(("AVX2 + FMA", Box::new(|q: &[f32], u: &[u8]| unsafe { dot_avx2(q, u) })));
    }
    for (what, f) in &kernels {
        let got = pass(f.as_ref());
        let diff = got
            .iter()
            .zip(&want)
            .map(|(a, b)| ((a - b) / b.abs().max(f64::MIN_POSITIVE)).abs())
            .fold(0.0f64, f64::max);
        let mut ns = time(n, || {
            std::hint::black_box(pass(f.as_ref()));
            Ok(())
        })?;
        println!("  {what:56} {} (sums differ by <= {diff:.1e})", percentiles(&mut ns));
    }
    Ok(())
}
