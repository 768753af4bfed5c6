//! Forward-pass timing of the wgpu backend (and optionally the CPU backend beside it) on
//! SqueezeNet v1.1 and GoogLeNet (real weights from `../shared/models`) and AlexNet up to pool5
//! (the BVLC prototxt with seeded random weights: the timing does not depend on the values).
//!
//! Method: per (model, batch) a few untimed passes, then timed passes until `--runs` or the
//! time budget is reached; reported: median wall time per image (host clock around the whole
//! `forward` call: input upload, kernels, read-back of the tap), images/s from it, and the
//! median device time per image from timestamp queries where the adapter has them.
//! Input: seeded random values of the model's input size (timing does not depend on them).
//!
//! `cargo bench -p dejavu-engine-wgpu --bench gpu_forward -- [--software] [--cpu] [--batches 1,8,64]`

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use clap::Parser;
use dejavu_engine::{Backend, CpuBackend};
use dejavu_engine_wgpu::{AdapterChoice, WgpuBackend};
use dejavu_net::{Model, Preprocess, ResizeMode, Weights, WeightsOrigin};
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};

#[derive(Parser)]
struct Args {
    /// Use the software adapter (lavapipe / llvmpipe) instead of a hardware GPU.
    #[arg(long)]
    software: bool,
    /// Also time the CPU backend on the same configurations.
    #[arg(long)]
    cpu: bool,
    /// CPU threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    #[arg(long, value_delimiter = ',', default_values_t = vec![String::from("squeezenet"), String::from("googlenet"), String::from("alexnet")])]
    models: Vec<String>,
    #[arg(long, value_delimiter = ',', default_values_t = vec![1usize, 8, 64])]
    batches: Vec<usize>,
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    #[arg(long, default_value_t = 20)]
    runs: usize,
    /// Stop timing a configuration after this many seconds (at least one timed run).
    #[arg(long, default_value_t = 8.0)]
    budget_s: f64,
    /// The `models` folder of ../shared.
    #[arg(long, env = "DEJAVU_SHARED_MODELS")]
    models_dir: Option<PathBuf>,
    /// Ignored (cargo bench passes it).
    #[arg(long, hide = true)]
    bench: bool,
}

struct Spec {
    name: &'static str,
    prototxt: &'static str,
    weights: Option<&'static str>,
    tap: &'static str,
    size: usize,
}

const SPECS: [Spec; 3] = [
    Spec { name: "squeezenet", prototxt: "squeezenet_v1.1_imagenet/deploy.prototxt", weights: Some("squeezenet_v1.1_imagenet/model.safetensors"), tap: "prob", size: 227 },
    Spec { name: "googlenet", prototxt: "bvlc_googlenet_imagenet/deploy.prototxt", weights: Some("bvlc_googlenet_imagenet/model.safetensors"), tap: "prob", size: 224 },
    Spec { name: "alexnet", prototxt: "prototxt/bvlc_alexnet.prototxt", weights: None, tap: "pool5", size: 227 },
];

fn load(dir: &Path, s: &Spec) -> Result<Model, String> {
    let proto = dir.join(s.prototxt);
    let net = dejavu_net::prototxt::load_prototxt(&proto).map_err(|e| e.to_string())?;
    let (weights, origin) = match s.weights {
        Some(w) => {
            let p = dir.join(w);
            (Weights::load_safetensors(&p, &net).map_err(|e| e.to_string())?, WeightsOrigin::Pretrained(p))
        }
        None => {
            let shapes = net.blob_shapes().map_err(|e| e.to_string())?;
            (Weights::seeded_random(&net, &shapes, 1), WeightsOrigin::SeededRandom(1))
        }
    };
    Ok(Model {
        name: s.name.into(),
        net,
        weights,
        weights_origin: origin,
        preprocess: Preprocess { input_w: s.size, input_h: s.size, mean_bgr: [104.0, 117.0, 123.0], scale: 1.0, resize: ResizeMode::Whole },
        labels: None,
        source: proto.display().to_string(),
    })
}

struct Row {
    backend: String,
    model: String,
    tap: String,
    batch: usize,
    runs: usize,
    wall_ms_img: f64,
    device_ms_img: Option<f64>,
}

/// A progress note that shows even when the bar is hidden (output not a terminal).
fn note(bar: &ProgressBar, msg: String) {
    bar.suspend(|| eprintln!("{msg}"));
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Runs and median wall ms/image of a backend without device timings.
fn time(backend: &mut dyn Backend, input: &[f32], batch: usize, tap: &str, a: &Args) -> Result<(usize, f64), String> {
    for _ in 0..a.warmup {
        backend.forward(input, batch, &[tap]).map_err(|e| e.to_string())?;
    }
    let mut wall = Vec::new();
    let start = Instant::now();
    while wall.len() < a.runs.max(1) && (wall.is_empty() || start.elapsed() < Duration::from_secs_f64(a.budget_s)) {
        let t = Instant::now();
        backend.forward(input, batch, &[tap]).map_err(|e| e.to_string())?;
        wall.push(t.elapsed().as_secs_f64() * 1e3 / batch as f64);
    }
    Ok((wall.len(), median(&mut wall)))
}

fn main() {
    let a = Args::parse();
    let dir = a
        .models_dir
        .clone()
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/models"));
    let choice = if a.software { AdapterChoice::Software } else { AdapterChoice::Hardware };
    let specs: Vec<&Spec> = SPECS.iter().filter(|s| a.models.iter().any(|m| m == s.name)).collect();
    let per_backend = if a.cpu { 2 } else { 1 };
    let bar = ProgressBar::new((specs.len() * a.batches.len() * per_backend) as u64);
    bar.set_style(ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}").unwrap_or_else(|_| ProgressStyle::default_bar()));
    let mut rows: Vec<Row> = Vec::new();
    let mut device_name = String::new();
    for s in specs {
        let model = match load(&dir, s) {
            Ok(m) => m,
            Err(e) => {
                note(&bar, format!("{}: skipped: {e}", s.name));
                bar.inc((a.batches.len() * per_backend) as u64);
                continue;
            }
        };
        let mut gpu = match WgpuBackend::new(&model, choice) {
            Ok(g) => g,
            Err(e) => {
                eprintln!("error: {e}");
                std::process::exit(2);
            }
        };
        device_name = gpu.name();
        let mut cpu = if a.cpu { CpuBackend::new(&model, a.threads).ok() } else { None };
        let len = 3 * s.size * s.size;
        for &batch in &a.batches {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(batch as u64);
            let input: Vec<f32> = (0..batch * len).map(|_| rng.random_range(-100.0f32..100.0)).collect();
            bar.set_message(format!("{} batch {batch} gpu", s.name));
            // Warm-up and timed runs through the trait, device time from the backend's timings.
            let mut wall = Vec::new();
            let mut dev = Vec::new();
            let mut err = None;
            for _ in 0..a.warmup {
                if let Err(e) = gpu.forward(&input, batch, &[s.tap]) {
                    err = Some(e.to_string());
                    break;
                }
            }
            let start = Instant::now();
            while err.is_none() && wall.len() < a.runs.max(1) && (wall.is_empty() || start.elapsed() < Duration::from_secs_f64(a.budget_s)) {
                let t = Instant::now();
                if let Err(e) = gpu.forward(&input, batch, &[s.tap]) {
                    err = Some(e.to_string());
                    break;
                }
                wall.push(t.elapsed().as_secs_f64() * 1e3 / batch as f64);
                if let Some(d) = gpu.last_timings().and_then(|t| t.device) {
                    dev.push(d.as_secs_f64() * 1e3 / batch as f64);
                }
            }
            bar.inc(1);
            if let Some(e) = err {
                note(&bar, format!("{} batch {batch}: gpu failed: {e}", s.name));
            } else {
                rows.push(Row {
                    backend: "gpu".into(),
                    model: s.name.into(),
                    tap: s.tap.into(),
                    batch,
                    runs: wall.len(),
                    wall_ms_img: median(&mut wall),
                    device_ms_img: if dev.is_empty() { None } else { Some(median(&mut dev)) },
                });
                if batch == *a.batches.iter().max().unwrap_or(&batch)
                    && let Some(t) = gpu.last_timings()
                {
                    let mut layers = t.layers.clone();
                    layers.sort_by_key(|y| std::cmp::Reverse(y.1));
                    let top: Vec<String> = layers.iter().take(5).map(|(l, d)| format!("{l} {:.3} ms", d.as_secs_f64() * 1e3)).collect();
                    if !top.is_empty() {
                        note(&bar, format!("{} batch {batch}: slowest layers (device): {}", s.name, top.join(", ")));
                    }
                }
            }
            if let Some(c) = cpu.as_mut() {
                bar.set_message(format!("{} batch {batch} cpu", s.name));
                match time(c, &input, batch, s.tap, &a) {
                    Ok((runs, w)) => rows.push(Row { backend: c.name(), model: s.name.into(), tap: s.tap.into(), batch, runs, wall_ms_img: w, device_ms_img: None }),
                    Err(e) => note(&bar, format!("{} batch {batch}: cpu failed: {e}", s.name)),
                }
                bar.inc(1);
            }
        }
    }
    bar.finish_and_clear();
    println!();
    println!("device: {device_name}");
    println!("| backend | model | up to | batch | runs | wall ms/img | img/s (wall) | device ms/img | img/s (device) |");
    println!("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |");
    for r in &rows {
        let (d, ds) = match r.device_ms_img {
            Some(d) => (format!("{d:.3}"), format!("{:.0}", 1e3 / d)),
            None => ("-".into(), "-".into()),
        };
        println!(
            "| {} | {} | {} | {} | {} | {:.3} | {:.0} | {} | {} |",
            r.backend, r.model, r.tap, r.batch, r.runs, r.wall_ms_img, 1e3 / r.wall_ms_img, d, ds
        );
    }
}
