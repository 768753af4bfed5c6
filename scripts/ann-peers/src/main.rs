//! hnsw_rs on the vectors of one `scale build` run: `ann-peers DIR DIM THREADS M EFC` reads
//! `DIR/base.f32` and `DIR/queries.f32` (the f16-rounded places and the held-out queries that
//! `scale build` wrote for faiss), inserts the places in batches of 64 on THREADS threads (the
//! map's own pattern: `ANN_BATCH` rows at a time on rayon's pool), then answers every query one
//! at a time at several search efforts, top 10, against the exact top 10 of a brute-force scan.
//! M and ef_construction as the map's graph and faiss in the same run. One JSON line.

use std::time::Instant;

use hnsw_rs::prelude::{DistL2, Hnsw};
use rayon::prelude::*;

const BATCH: usize = 64;
const K: usize = 10;

fn read_f32(path: &str, dim: usize) -> Result<Vec<Vec<f32>>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{path}: {e}"))?;
    if bytes.len() % (4 * dim) != 0 {
        return Err(format!("{path}: {} bytes is not a whole number of {dim}-d rows", bytes.len()));
    }
    let values: Vec<f32> =
        bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    Ok(values.chunks_exact(dim).map(<[f32]>::to_vec).collect())
}

fn rss_mb() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map_or(0, |kb| kb / 1024)
}

/// The exact `K` nearest rows of `base` to `q` (squared L2, ties by index).
fn exact(base: &[Vec<f32>], q: &[f32]) -> Vec<usize> {
    let mut d: Vec<(f32, usize)> = base
        .iter()
        .enumerate()
        .map(|(i, r)| (r.iter().zip(q).map(|(a, b)| (a - b) * (a - b)).sum::<f32>(), i))
        .collect();
    d.select_nth_unstable_by(K, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    d.truncate(K);
    d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    d.into_iter().map(|(_, i)| i).collect()
}

fn main() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [dir, dim, threads, m, efc] = args.as_slice() else {
        return Err("usage: ann-peers DIR DIM THREADS M EF_CONSTRUCTION".into());
    };
    let m: usize = m.parse().map_err(|e| format!("M {m}: {e}"))?;
    let efc: usize = efc.parse().map_err(|e| format!("EF_CONSTRUCTION {efc}: {e}"))?;
    let dim: usize = dim.parse().map_err(|e| format!("DIM {dim}: {e}"))?;
    let threads: usize = threads.parse().map_err(|e| format!("THREADS {threads}: {e}"))?;
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .map_err(|e| e.to_string())?;
    let base = read_f32(&format!("{dir}/base.f32"), dim)?;
    let queries = read_f32(&format!("{dir}/queries.f32"), dim)?;
    let n = base.len();
    if n <= K || queries.is_empty() {
        return Err(format!(
            "{dir}: {n} places and {} queries; the benchmark needs more than {K} places and a query",
            queries.len()
        ));
    }
    let truth: Vec<Vec<usize>> = queries.par_iter().map(|q| exact(&base, q)).collect();

    let rss_before = rss_mb();
    let layers = 16.min((n.max(2) as f64).ln().ceil() as usize);
    let hnsw: Hnsw<f32, DistL2> = Hnsw::new(m, n, layers, efc, DistL2 {});
    let t = Instant::now();
    let tenth = (n / 10).max(1);
    for (c, chunk) in base.chunks(BATCH).enumerate() {
        let batch: Vec<(&Vec<f32>, usize)> =
            chunk.iter().enumerate().map(|(i, v)| (v, c * BATCH + i)).collect();
        hnsw.parallel_insert(&batch);
        let done = c * BATCH + chunk.len();
        if done / tenth != (done - chunk.len()) / tenth {
            // progress on stderr (stdout carries the result)
            eprintln!("ann-peers: inserted {done} of {n}");
        }
    }
    let insert_s = t.elapsed().as_secs_f64();
    let graph_mb = rss_mb().saturating_sub(rss_before);

    let mut hnsw = hnsw;
    hnsw.set_searching_mode(true);
    let mut efforts = Vec::new();
    for ef in [32usize, 64, 128, 256, 512] {
        eprintln!("ann-peers: querying at ef {ef}");
        let mut times = Vec::with_capacity(queries.len());
        let (mut r1, mut r10) = (0usize, 0usize);
        for (q, want) in queries.iter().zip(&truth) {
            let t = Instant::now();
            let got = hnsw.search(q, K, ef);
            times.push(t.elapsed().as_secs_f64() * 1e3);
            let ids: Vec<usize> = got.iter().map(|g| g.d_id).collect();
            r1 += usize::from(ids.first() == want.first());
            r10 += ids.iter().filter(|i| want.contains(i)).count();
        }
        times.sort_by(f64::total_cmp);
        let pct = |p: f64| times[((times.len() - 1) as f64 * p).round() as usize];
        efforts.push(format!(
            "{{\"ef\":{ef},\"p50_ms\":{:.3},\"p99_ms\":{:.3},\"recall1\":{:.4},\"recall10\":{:.4}}}",
            pct(0.5),
            pct(0.99),
            r1 as f64 / queries.len() as f64,
            r10 as f64 / (K * queries.len()) as f64
        ));
    }
    println!(
        "{{\"phase\":\"hnsw_rs\",\"places\":{n},\"dim\":{dim},\"threads\":{threads},\"M\":{m},\"ef_construction\":{efc},\"batch\":{BATCH},\"insert_s\":{insert_s:.2},\"insert_per_s\":{:.0},\"graph_rss_mb\":{graph_mb},\"efforts\":[{}]}}",
        n as f64 / insert_s,
        efforts.join(",")
    );
    Ok(())
}
