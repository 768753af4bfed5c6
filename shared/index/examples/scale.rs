//! The map at scale (`scripts/bench-scale.sh` runs it; figures in docs/PERFORMANCE.md, Map at
//! scale). Two phases, each its own process so that the resident memory measured is the map's:
//!
//! - `build`: real descriptors from descriptor caches (`dejavu eval`'s, `DJVDESC2` files of the
//!   `--input-dim` layer) are projected to `--dim` values by `dejavu train-projection`'s default
//!   PCA (signed square root of the input, no whitening; `--whiten RHO` whitens with shrinkage ρ,
//!   without the square root, which makes the projected cloud nearly isotropic: the worst case for
//!   a graph index), trained on those same descriptors, then L2-normalised; every third one is held
//!   out as a query, the rest are places. Distractor places are drawn from the Gaussian fitted to
//!   the projected real descriptors (mean and full covariance), L2-normalised like them, until the
//!   map holds `--places`. Every place is inserted through `DurableMap` (f16 codes, approximate
//!   index, flush `never`), timed; the vectors are also written to `OUT/base.f32` and
//!   `OUT/queries.f32` for faiss (`scripts/bench-scale-faiss.py`). With `--rebuild`, the index file
//!   is then deleted and the map reopened: the rebuild time.
//! - `query`: reopens the map (reload time, resident memory), runs every query at several
//!   search efforts (top-10, p50/p99), then the exact search on the same map (ground truth and its
//!   own p50/p99), and prints recall@1/@10 of each effort. `--graph f32|f16` holds the graph's
//!   vectors at that precision instead of the default 8-bit codes (an index file of the other precision is
//!   refused and the graph rebuilt from the map file, as the mapper does). `--expansion-add N`
//!   builds the graph at that `expansion_add` (default the map's, 128), `--connectivity M` at
//!   that M (default the map's, 16), `--leading-values N` over each place's first N values
//!   (default all); `query` needs the same (a graph of other parameters is refused and
//!   rebuilt).
//!
//! Output: one JSON object per phase on stdout; progress on stderr.

use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use dejavu_index::{
    AnnParams, DurableMap, FlushPolicy, GraphPrecision, IndexKind, IndexOptions, MapFile,
    MapFormat, MapSpec, Precision, index_path,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

struct Args {
    phase: String,
    places: usize,
    dim: usize,
    input_dim: usize,
    cache: PathBuf,
    out: PathBuf,
    queries: usize,
    rebuild: bool,
    threads: usize,
    graph: GraphPrecision,
    expansion_add: usize,
    connectivity: usize,
    leading_values: Option<usize>,
    whiten: Option<f64>,
}

/// `dejavu eval`'s descriptor cache folder: $DEJAVU_CACHE, else $XDG_CACHE_HOME or ~/.cache,
/// then `dejavu/descriptors`.
fn default_cache() -> PathBuf {
    let env = |k| std::env::var_os(k).map(PathBuf::from);
    env("DEJAVU_CACHE").unwrap_or_else(|| {
        env("XDG_CACHE_HOME")
            .or_else(|| env("HOME").map(|h| h.join(".cache")))
            .unwrap_or_default()
            .join("dejavu/descriptors")
    })
}

fn parse() -> Result<Args, String> {
    let mut a = Args {
        phase: String::new(),
        places: 10_000,
        dim: 256,
        input_dim: 50_176,
        cache: default_cache(),
        out: PathBuf::from("target/bench-scale"),
        queries: 500,
        rebuild: false,
        threads: 2,
        graph: GraphPrecision::default(),
        expansion_add: AnnParams::default().expansion_add,
        connectivity: AnnParams::default().connectivity,
        leading_values: None,
        whiten: None,
    };
    let mut it = std::env::args().skip(1);
    a.phase = it.next().ok_or("usage: scale build|query [--places N] [--dim D] ...")?;
    while let Some(k) = it.next() {
        let mut v = || it.next().ok_or(format!("{k} needs a value"));
        let num = |s: String| s.parse::<usize>().map_err(|e| format!("{k} {s}: {e}"));
        match k.as_str() {
            "--places" => a.places = num(v()?)?,
            "--dim" => a.dim = num(v()?)?,
            "--input-dim" => a.input_dim = num(v()?)?,
            "--queries" => a.queries = num(v()?)?,
            "--threads" => a.threads = num(v()?)?,
            "--cache" => a.cache = PathBuf::from(v()?),
            "--out" => a.out = PathBuf::from(v()?),
            "--rebuild" => a.rebuild = true,
            "--expansion-add" => a.expansion_add = num(v()?)?,
            "--connectivity" => a.connectivity = num(v()?)?,
            "--leading-values" => a.leading_values = Some(num(v()?)?),
            "--whiten" => {
                let s = v()?;
                a.whiten = Some(s.parse::<f64>().map_err(|e| format!("{k} {s}: {e}"))?);
            }
            "--graph" => a.graph = v()?.parse().map_err(|e| format!("--graph: {e}"))?,
            _ => return Err(format!("unknown argument {k}")),
        }
    }
    Ok(a)
}

fn spec(dim: usize) -> MapSpec {
    MapSpec { model: "squeezenet1_1".into(), layer: "pool5".into(), dim }
}

fn format() -> MapFormat {
    MapFormat { precision: Precision::F16, projection: "bench-pca".into() }
}

fn approximate(a: &Args) -> IndexOptions {
    let mut o = IndexOptions { kind: IndexKind::Approximate, ..IndexOptions::default() };
    o.params.quantization = a.graph;
    o.params.expansion_add = a.expansion_add;
    o.params.connectivity = a.connectivity;
    o.params.leading_values = a.leading_values;
    o
}

/// The bench's map file, opened with the approximate index (its graph at `--graph`, built at
/// `--expansion-add` and `--connectivity`).
fn open_map(path: &Path, spec: &MapSpec, a: &Args) -> Result<DurableMap, String> {
    DurableMap::open_indexed(path, spec, &format(), FlushPolicy::Never, approximate(a))
        .map(|(dm, _)| dm)
        .map_err(|e| e.to_string())
}

/// Every `DJVDESC2` cache file of `dim`-value rows in `dir`, rows as f32.
fn real_descriptors(dir: &Path, dim: usize) -> Result<Vec<f32>, String> {
    let mut out = Vec::new();
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "desc"))
        .collect();
    names.sort();
    for p in names {
        let mut f = std::fs::File::open(&p).map_err(|e| format!("{}: {e}", p.display()))?;
        let mut h = [0u8; 32];
        f.read_exact(&mut h).map_err(|e| format!("{}: {e}", p.display()))?;
        let word = |i: usize| u64::from_le_bytes(h[i..i + 8].try_into().unwrap_or_default());
        if &h[..8] != b"DJVDESC2" || word(16) as usize != dim {
            continue;
        }
        let rows = word(8) as usize;
        let mut bytes = vec![0u8; rows * dim * 2];
        f.read_exact(&mut bytes).map_err(|e| format!("{}: {e}", p.display()))?;
        out.extend(
            bytes
                .chunks_exact(2)
                .map(|b| half::f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32()),
        );
    }
    if out.is_empty() {
        return Err(format!("no {dim}-d descriptor cache in {}", dir.display()));
    }
    Ok(out)
}

fn normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt() as f32;
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x /= n);
    }
}

/// Mean and lower Cholesky factor of the covariance of `rows` (`n × d`), with a small ridge.
fn fit_gaussian(rows: &[f32], d: usize) -> (Vec<f64>, Vec<f64>) {
    let n = rows.len() / d;
    let mut mean = vec![0f64; d];
    for r in rows.chunks_exact(d) {
        mean.iter_mut().zip(r).for_each(|(m, x)| *m += f64::from(*x) / n as f64);
    }
    let mut cov = vec![0f64; d * d];
    for r in rows.chunks_exact(d) {
        let c: Vec<f64> = r.iter().zip(&mean).map(|(x, m)| f64::from(*x) - m).collect();
        for i in 0..d {
            for j in 0..=i {
                cov[i * d + j] += c[i] * c[j] / (n as f64 - 1.0);
            }
        }
    }
    let trace = (0..d).map(|i| cov[i * d + i]).sum::<f64>() / d as f64;
    for i in 0..d {
        cov[i * d + i] += 1e-6 * trace;
    }
    let mut l = vec![0f64; d * d];
    for i in 0..d {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i * d + k] * l[j * d + k]).sum();
            l[i * d + j] = if i == j {
                (cov[i * d + i] - s).max(1e-30).sqrt()
            } else {
                (cov[i * d + j] - s) / l[j * d + j]
            };
        }
    }
    (mean, l)
}

fn sample(mean: &[f64], l: &[f64], rng: &mut ChaCha8Rng) -> Vec<f32> {
    use rand::Rng;
    let d = mean.len();
    let z: Vec<f64> = (0..d)
        .map(|_| {
            let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
            let u2: f64 = rng.random();
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        })
        .collect();
    let mut x: Vec<f32> = (0..d)
        .map(|i| (mean[i] + (0..=i).map(|k| l[i * d + k] * z[k]).sum::<f64>()) as f32)
        .collect();
    normalise(&mut x);
    x
}

fn write_f32(w: &mut impl Write, v: &[f32]) -> std::io::Result<()> {
    for x in v {
        w.write_all(&x.to_le_bytes())?;
    }
    Ok(())
}

fn status_kb(field: &str) -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

fn file_len(p: &Path) -> u64 {
    std::fs::metadata(p).map_or(0, |m| m.len())
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn build(a: &Args) -> Result<(), String> {
    std::fs::create_dir_all(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;
    let map_path = a.out.join("map.djm");
    for p in [map_path.clone(), index_path(&map_path)] {
        let _ = std::fs::remove_file(&p);
    }
    let _ = std::fs::remove_file(a.out.join("map.djm.index.meta"));
    let t0 = Instant::now();
    let raw = real_descriptors(&a.cache, a.input_dim)?;
    let n_real = raw.len() / a.input_dim;
    let purpose = dejavu_projection::Purpose {
        model: "squeezenet1_1".into(),
        layer: "pool5".into(),
        training: format!("{} cached descriptors of the shipped datasets (bench only)", n_real),
    };
    let params = dejavu_projection::PcaParams {
        dim: a.dim.min(n_real - 1),
        shrinkage: a.whiten,
        input_sqrt: a.whiten.is_none(),
        output_sqrt: false,
        output_l2: true,
    };
    let proj = dejavu_projection::train_pca(&raw, a.input_dim, &params, purpose)
        .map_err(|e| e.to_string())?;
    let projected = proj.apply_batch(&raw).map_err(|e| e.to_string())?;
    drop(raw);
    let d = proj.out_dim();
    let prep_s = t0.elapsed().as_secs_f64();
    let rows: Vec<&[f32]> = projected.chunks_exact(d).collect();
    let queries: Vec<&[f32]> = rows.iter().copied().step_by(3).take(a.queries).collect();
    let real_places: Vec<&[f32]> =
        rows.iter().enumerate().filter(|(i, _)| i % 3 != 0).map(|(_, r)| *r).collect();
    let (mean, l) = fit_gaussian(&projected, d);
    let mut qf = BufWriter::new(
        std::fs::File::create(a.out.join("queries.f32")).map_err(|e| e.to_string())?,
    );
    for q in &queries {
        write_f32(&mut qf, q).map_err(|e| e.to_string())?;
    }
    qf.flush().map_err(|e| e.to_string())?;
    let mut bf =
        BufWriter::new(std::fs::File::create(a.out.join("base.f32")).map_err(|e| e.to_string())?);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    // real places spread evenly through the map, distractors around them
    let every = (a.places / real_places.len().max(1)).max(1);
    let mut dm = open_map(&map_path, &spec(d), a)?;
    let mut real = real_places.iter();
    let t1 = Instant::now();
    let mut gen_s = 0.0;
    for i in 0..a.places {
        let tg = Instant::now();
        let v = match (i % every == 0).then(|| real.next()).flatten() {
            Some(r) => r.to_vec(),
            None => sample(&mean, &l, &mut rng),
        };
        // faiss gets the values the map stores (f16 codes)
        let stored: Vec<f32> = v.iter().map(|x| half::f16::from_f32(*x).to_f32()).collect();
        write_f32(&mut bf, &stored).map_err(|e| e.to_string())?;
        gen_s += tg.elapsed().as_secs_f64();
        dm.insert(i as u64, i as u64, &v).map_err(|e| e.to_string())?;
        progress("inserted", i + 1, a.places, t1.elapsed().as_secs_f64() - gen_s);
    }
    let insert_s = t1.elapsed().as_secs_f64() - gen_s;
    bf.flush().map_err(|e| e.to_string())?;
    let ts = Instant::now();
    dm.sync().map_err(|e| e.to_string())?;
    let save_s = ts.elapsed().as_secs_f64();
    drop(dm);
    let mut rebuild_s = f64::NAN;
    if a.rebuild {
        // without its index file: rebuilt from the map file (and saved again on drop)
        std::fs::remove_file(index_path(&map_path)).map_err(|e| e.to_string())?;
        let tr = Instant::now();
        let dm = open_map(&map_path, &spec(d), a)?;
        rebuild_s = tr.elapsed().as_secs_f64();
        drop(dm);
    }
    println!(
        "{{\"phase\":\"build\",\"places\":{},\"dim\":{d},\"whiten\":{},\"real_places\":{},\"queries\":{},\"connectivity\":{},\"expansion_add\":{},\"graph_dim\":{},\"prepare_s\":{prep_s:.1},\"insert_s\":{insert_s:.2},\"insert_per_s\":{:.0},\"final_save_s\":{save_s:.2},\"rebuild_s\":{rebuild_s:.2},\"map_file_bytes\":{},\"index_file_bytes\":{}}}",
        a.places,
        a.whiten.map_or("null".to_string(), |r| r.to_string()),
        real_places.len().min(a.places),
        queries.len(),
        a.connectivity,
        a.expansion_add,
        approximate(a).params.graph_dim(d),
        a.places as f64 / insert_s,
        file_len(&map_path),
        file_len(&index_path(&map_path)),
    );
    Ok(())
}

/// A line on stderr at every tenth of `total` (stdout carries the results).
fn progress(what: &str, done: usize, total: usize, secs: f64) {
    let step = (total / 10).max(1);
    if done.is_multiple_of(step) || done == total {
        eprintln!("scale: {what} {done} of {total} ({:.0}/s)", done as f64 / secs.max(1e-9));
    }
}

fn read_f32(p: &Path, d: usize) -> Result<Vec<Vec<f32>>, String> {
    let b = std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()))?;
    Ok(b.chunks_exact(4 * d)
        .map(|r| r.chunks_exact(4).map(|x| f32::from_le_bytes([x[0], x[1], x[2], x[3]])).collect())
        .collect())
}

fn query(a: &Args) -> Result<(), String> {
    let map_path = a.out.join("map.djm");
    let (spec_in_file, _, _) = MapFile::read_header_info(&map_path).map_err(|e| e.to_string())?;
    let d = spec_in_file.dim;
    let rss0 = status_kb("VmRSS:");
    let t0 = Instant::now();
    let mut dm = open_map(&map_path, &spec_in_file, a)?;
    let reload_s = t0.elapsed().as_secs_f64();
    let idx = dm.index_report().map(|r| r.to_string()).unwrap_or_default();
    let rss = status_kb("VmRSS:");
    let hwm = status_kb("VmHWM:");
    let queries = read_f32(&a.out.join("queries.f32"), d)?;
    let efforts = [(32usize, 32usize), (64, 64), (128, 128), (256, 256), (512, 512), (1024, 1024)];
    let mut runs = Vec::new();
    for &(ef, cand) in &efforts {
        eprintln!("scale: querying at ef {ef}");
        dm.set_search_params(ef, cand);
        let mut times = Vec::new();
        let mut found = Vec::new();
        for q in &queries {
            let t = Instant::now();
            let m = dm.map().knn_by_descriptor(q, 10).map_err(|e| e.to_string())?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
            found.push(m.iter().map(|m| m.seq).collect::<Vec<_>>());
        }
        times.sort_by(f64::total_cmp);
        runs.push((ef, cand, percentile(&times, 0.5), percentile(&times, 0.99), found));
    }
    let index_bytes = dm.map().index_bytes();
    let descriptor_bytes = dm.map().descriptor_bytes();
    drop(dm);
    // the exact search on the same stored values: ground truth, and its own cost
    let (mut exact, _) = MapFile::load(&map_path).map_err(|e| e.to_string())?;
    exact.set_index(IndexOptions::exact()).map_err(|e| e.to_string())?;
    let mut times = Vec::new();
    let mut truth = Vec::new();
    for q in &queries {
        let t = Instant::now();
        let m = exact.knn_by_descriptor(q, 10).map_err(|e| e.to_string())?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        truth.push(m.iter().map(|m| m.seq).collect::<Vec<_>>());
    }
    times.sort_by(f64::total_cmp);
    let mut efforts_json = Vec::new();
    for (ef, cand, p50, p99, found) in &runs {
        let (mut r1, mut r10) = (0usize, 0usize);
        for (f, t) in found.iter().zip(&truth) {
            r1 += usize::from(f.first() == t.first());
            r10 += f.iter().filter(|s| t.contains(s)).count();
        }
        let nq = truth.len().max(1);
        efforts_json.push(format!(
            "{{\"expansion_search\":{ef},\"candidates\":{cand},\"p50_ms\":{p50:.3},\"p99_ms\":{p99:.3},\"recall1\":{:.4},\"recall10\":{:.4}}}",
            r1 as f64 / nq as f64,
            r10 as f64 / (10 * nq) as f64
        ));
    }
    println!(
        "{{\"phase\":\"query\",\"places\":{},\"dim\":{d},\"threads\":{},\"reload_s\":{reload_s:.2},\"index_report\":{:?},\"rss_before_mb\":{:.0},\"rss_mb\":{:.0},\"peak_rss_mb\":{:.0},\"index_mb\":{:.0},\"descriptor_mb\":{:.0},\"exact_p50_ms\":{:.3},\"exact_p99_ms\":{:.3},\"efforts\":[{}]}}",
        exact.len(),
        a.threads,
        idx,
        rss0 as f64 / 1024.0,
        rss as f64 / 1024.0,
        hwm as f64 / 1024.0,
        index_bytes as f64 / 1e6,
        descriptor_bytes as f64 / 1e6,
        percentile(&times, 0.5),
        percentile(&times, 0.99),
        efforts_json.join(",")
    );
    Ok(())
}

fn main() -> std::process::ExitCode {
    let run = || -> Result<(), String> {
        let a = parse()?;
        rayon::ThreadPoolBuilder::new()
            .num_threads(a.threads)
            .build_global()
            .map_err(|e| e.to_string())?;
        match a.phase.as_str() {
            "build" => build(&a),
            "query" => query(&a),
            p => Err(format!("unknown phase {p}: build or query")),
        }
    };
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("scale: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
