//! `dejavu bench`: times the forward pass of a model on a seeded random input (warm-up, then
//! timed runs) and reports median and p90 ms/image and the achieved GFLOP/s, the FLOPs counted
//! from the layer shapes (convolutions and inner products, 2 per multiply-add).

use std::time::Instant;

use anyhow::Context;
use dejavu_config::Backend;
use dejavu_engine::Backend as _;
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};

use super::models::ModelArgs;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Stop the forward at this layer or blob (default: the network's last blob).
    #[arg(long)]
    pub layer: Option<String>,
    /// Images per forward pass.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Which backend runs the network.
    #[arg(long, value_enum, default_value_t = Backend::Cpu)]
    pub backend: Backend,
    /// Untimed forward passes first.
    #[arg(long, default_value_t = 5)]
    pub warmup: usize,
    /// Timed forward passes.
    #[arg(long, default_value_t = 30)]
    pub runs: usize,
    /// Also time every planned step once (CPU backend only).
    #[arg(long)]
    pub profile: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Opens the backend a `--backend` flag names (`auto`: a hardware GPU when present, else the CPU).
pub fn open_backend(
    kind: Backend,
    model: &dejavu_net::Model,
    threads: usize,
) -> anyhow::Result<Box<dyn dejavu_engine::Backend>> {
    Ok(dejavu_engine_wgpu::open_backend(kind.into(), model, threads)?)
}

/// Median and p90 of a sorted sample.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.batch >= 1, "--batch must be at least 1");
    anyhow::ensure!(args.runs >= 1, "--runs must be at least 1");
    let model = args.model.load()?;
    let layer = match &args.layer {
        Some(l) => l.clone(),
        None => model
            .net
            .layers
            .last()
            .and_then(|l| l.tops.first())
            .cloned()
            .with_context(|| format!("model {} has no layers", model.name))?,
    };
    let threads = if args.threads == 0 {
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
    } else {
        args.threads
    };
    let flops = dejavu_engine::flops(&model, &[layer.as_str()])?;
    let mut backend = open_backend(args.backend, &model, threads)?;
    let p = &model.preprocess;
    let per_image = 3 * p.input_w * p.input_h;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
    let input: Vec<f32> =
        (0..args.batch * per_image).map(|_| rng.random_range(-120.0f32..120.0)).collect();
    let taps = [layer.as_str()];

    let bar = if args.json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new((args.warmup + args.runs) as u64)
    };
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("bench");
    for _ in 0..args.warmup {
        backend.forward(&input, args.batch, &taps)?;
        bar.inc(1);
    }
    let mut ms = Vec::with_capacity(args.runs);
    for _ in 0..args.runs {
        let t = Instant::now();
        backend.forward(&input, args.batch, &taps)?;
        ms.push(t.elapsed().as_secs_f64() * 1e3 / args.batch as f64);
        bar.inc(1);
    }
    bar.finish_and_clear();
    ms.sort_by(f64::total_cmp);
    let median = quantile(&ms, 0.5);
    let p90 = quantile(&ms, 0.9);
    let gflops = flops as f64 / (median * 1e6);
    let weights = match &model.weights_origin {
        dejavu_net::WeightsOrigin::Pretrained(p) => format!("pretrained ({})", p.display()),
        dejavu_net::WeightsOrigin::SeededRandom(s) => {
            format!("SEEDED RANDOM (seed {s}): timing only")
        }
    };
    if args.json {
        let v = serde_json::json!({
            "model": model.name,
            "weights": weights,
            "backend": backend.name(),
            "layer": layer,
            "batch": args.batch,
            "threads": threads,
            "runs": args.runs,
            "median_ms_per_image": median,
            "p90_ms_per_image": p90,
            "gflop_per_image": flops as f64 / 1e9,
            "gflops": gflops,
        });
        println!("{v}");
    } else {
        println!("model    {} (weights: {weights})", model.name);
        println!("backend  {}", backend.name());
        println!(
            "layer    {layer}   batch {}   threads {threads}   runs {}",
            args.batch, args.runs
        );
        println!("median   {median:.3} ms/image   p90 {p90:.3} ms/image");
        println!("compute  {:.3} GFLOP/image   {gflops:.1} GFLOP/s", flops as f64 / 1e9);
    }
    if args.profile {
        let mut cpu = dejavu_engine::CpuBackend::new(&model, threads)?;
        cpu.forward(&input, args.batch, &taps)?;
        println!("{:<48} {:>9} {:>9}", "step (cpu)", "ms/batch", "GFLOP/s");
        for (name, t, gf) in cpu.profile_steps(&input, args.batch, &taps)? {
            println!("{name:<48} {t:>9.3} {gf:>9.1}");
        }
    }
    Ok(())
}
