//! Forward-pass timing of the wgpu backend (and optionally the CPU backend beside it) on the
//! registry's SqueezeNet v1.1 and GoogLeNet (to prob) and AlexNet up to pool5; models whose
//! weights are not on the search path run with seeded random weights (said so on stderr; the
//! timing does not depend on the values).
//!
//! Method: per (model, batch) a few untimed passes, then timed passes until `--runs` or the
//! time budget is reached; reported: median wall time per image (host clock around the whole
//! `forward` call: input upload, kernels, read-back of the tap), images/s from it, and the
//! median device time per image from timestamp queries where the adapter has them.
//! Input: seeded random values of the model's input size (timing does not depend on them).
//!
//! `cargo bench -p dejavu-engine-wgpu --bench gpu_forward -- [--software] [--cpu] [--batches 1,8,64]`

use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::Parser;
use dejavu_engine::{Backend, CpuBackend};
use dejavu_engine_wgpu::{AdapterChoice, WgpuBackend};
use dejavu_net::WeightsOrigin;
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
    /// A folder to look for model weights in first (then `DEJAVU_MODELS`, then ../shared/models).
    #[arg(long)]
    models_dir: Option<PathBuf>,
    /// Ignored (cargo bench passes it).
    #[arg(long, hide = true)]
    bench: bool,
}

/// (registry name, tap timed up to).
const SPECS: [(&str, &str); 3] =
    [("squeezenet", "prob"), ("googlenet", "prob"), ("alexnet", "pool5")];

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
fn time(
    backend: &mut dyn Backend,
    input: &[f32],
    batch: usize,
    tap: &str,
    a: &Args,
) -> Result<(usize, f64), String> {
    for _ in 0..a.warmup {
        backend.forward(input, batch, &[tap]).map_err(|e| e.to_string())?;
    }
    let mut wall = Vec::new();
    let start = Instant::now();
    while wall.len() < a.runs.max(1)
        && (wall.is_empty() || start.elapsed() < Duration::from_secs_f64(a.budget_s))
    {
        let t = Instant::now();
        backend.forward(input, batch, &[tap]).map_err(|e| e.to_string())?;
        wall.push(t.elapsed().as_secs_f64() * 1e3 / batch as f64);
    }
    Ok((wall.len(), median(&mut wall)))
}

fn main() {
    let a = Args::parse();
    let search = dejavu_net::SearchPath::standard(a.models_dir.as_slice(), "--models-dir");
    let choice = if a.software { AdapterChoice::Software } else { AdapterChoice::Hardware };
    let specs: Vec<(&str, &str)> =
        SPECS.iter().copied().filter(|(n, _)| a.models.iter().any(|m| m == n)).collect();
    let per_backend = if a.cpu { 2 } else { 1 };
    let bar = ProgressBar::new((specs.len() * a.batches.len() * per_backend) as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut rows: Vec<Row> = Vec::new();
    let mut device_name = String::new();
    for (name, tap) in specs {
        let model = match dejavu_net::load_model(name, &search) {
            Ok(m) => {
                if let WeightsOrigin::SeededRandom(_) = m.weights_origin {
                    note(
                        &bar,
                        format!(
                            "{name}: no weights found, timing with seeded random weights ({})",
                            m.source
                        ),
                    );
                }
                m
            }
            Err(e) => {
                note(&bar, format!("{}: skipped: {e}", name));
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
        let len = 3 * model.preprocess.input_w * model.preprocess.input_h;
        for &batch in &a.batches {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(batch as u64);
            let input: Vec<f32> =
                (0..batch * len).map(|_| rng.random_range(-100.0f32..100.0)).collect();
            bar.set_message(format!("{} batch {batch} gpu", name));
            // Warm-up and timed runs through the trait, device time from the backend's timings.
            let mut wall = Vec::new();
            let mut dev = Vec::new();
            let mut err = None;
            for _ in 0..a.warmup {
                if let Err(e) = gpu.forward(&input, batch, &[tap]) {
                    err = Some(e.to_string());
                    break;
                }
            }
            let start = Instant::now();
            while err.is_none()
                && wall.len() < a.runs.max(1)
                && (wall.is_empty() || start.elapsed() < Duration::from_secs_f64(a.budget_s))
            {
                let t = Instant::now();
                if let Err(e) = gpu.forward(&input, batch, &[tap]) {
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
                note(&bar, format!("{} batch {batch}: gpu failed: {e}", name));
            } else {
                rows.push(Row {
                    backend: "gpu".into(),
                    model: name.into(),
                    tap: tap.into(),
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
                    let top: Vec<String> = layers
                        .iter()
                        .take(5)
                        .map(|(l, d)| format!("{l} {:.3} ms", d.as_secs_f64() * 1e3))
                        .collect();
                    if !top.is_empty() {
                        note(
                            &bar,
                            format!(
                                "{} batch {batch}: slowest layers (device): {}",
                                name,
                                top.join(", ")
                            ),
                        );
                    }
                }
            }
            if let Some(c) = cpu.as_mut() {
                bar.set_message(format!("{} batch {batch} cpu", name));
                match time(c, &input, batch, tap, &a) {
                    Ok((runs, w)) => rows.push(Row {
                        backend: c.name(),
                        model: name.into(),
                        tap: tap.into(),
                        batch,
                        runs,
                        wall_ms_img: w,
                        device_ms_img: None,
                    }),
                    Err(e) => note(&bar, format!("{} batch {batch}: cpu failed: {e}", name)),
                }
                bar.inc(1);
            }
        }
    }
    bar.finish_and_clear();
    println!();
    println!("device: {device_name}");
    println!(
        "| backend | model | up to | batch | runs | wall ms/img | img/s (wall) | device ms/img | img/s (device) |"
    );
    println!("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |");
    for r in &rows {
        let (d, ds) = match r.device_ms_img {
            Some(d) => (format!("{d:.3}"), format!("{:.0}", 1e3 / d)),
            None => ("-".into(), "-".into()),
        };
        println!(
            "| {} | {} | {} | {} | {} | {:.3} | {:.0} | {} | {} |",
            r.backend,
            r.model,
            r.tap,
            r.batch,
            r.runs,
            r.wall_ms_img,
            1e3 / r.wall_ms_img,
            d,
            ds
        );
    }
}
