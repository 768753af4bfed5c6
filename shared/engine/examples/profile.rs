//! Per-step timing of the CPU backend on a prototxt with seeded random weights (profiling aid):
//! `cargo run --release -p dejavu-engine --example profile -- PROTOTXT [TAP] [BATCH] [THREADS] [ITERS]`
//! (`PROFILE_STEPS=1`: per-step medians and minima; `GEMM_CRATE=1`: convolutions on the `gemm`
//! crate instead of our AVX-512 kernel; `WEIGHTS=FILE.safetensors`: real weights; `INPUT_SCALE`: input
//! range, default 1000 x +-0.05).

use std::collections::BTreeMap;
use std::time::Instant;

use dejavu_engine::{Backend, CpuBackend};
use dejavu_net::{LayerKind, Model, Preprocess, ResizeMode, Tensor, Weights, WeightsOrigin};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let path = args.get(1).ok_or("usage: profile PROTOTXT [TAP] [BATCH] [THREADS] [ITERS]")?;
    let net = dejavu_net::prototxt::load_prototxt(std::path::Path::new(path))?;
    let shapes = net.blob_shapes()?;
    let mut layers = BTreeMap::new();
    let mut seed = 1u64;
    let mut rnd = |n: usize| -> Vec<f32> {
        (0..n)
            .map(|_| {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.1
            })
            .collect()
    };
    for (i, l) in net.layers.iter().enumerate() {
        let inp = shapes.layer_inputs[i].first().copied();
        let out = shapes.layer_outputs[i][0];
        let t = |shape: Vec<usize>, data: Vec<f32>| Tensor { shape, data };
        match &l.kind {
            LayerKind::Convolution(p) => {
                let cin = inp.ok_or("conv input")?.c / p.group;
                let k = cin * p.kernel_h * p.kernel_w;
                layers.insert(
                    l.name.clone(),
                    vec![
                        t(vec![p.num_output, cin, p.kernel_h, p.kernel_w], rnd(p.num_output * k)),
                        t(vec![p.num_output], rnd(p.num_output)),
                    ],
                );
            }
            LayerKind::InnerProduct(p) => {
                let k = inp.ok_or("fc input")?.len();
                layers.insert(
                    l.name.clone(),
                    vec![
                        t(vec![p.num_output, k], rnd(p.num_output * k)),
                        t(vec![p.num_output], rnd(p.num_output)),
                    ],
                );
            }
            LayerKind::BatchNorm { .. } => {
                layers.insert(
                    l.name.clone(),
                    vec![
                        t(vec![out.c], rnd(out.c)),
                        t(vec![out.c], vec![1.0; out.c]),
                        t(vec![1], vec![1.0]),
                    ],
                );
            }
            LayerKind::Scale { .. } => {
                layers.insert(
                    l.name.clone(),
                    vec![t(vec![out.c], vec![1.0; out.c]), t(vec![out.c], rnd(out.c))],
                );
            }
            _ => {}
        }
    }
    let (_, ishape) = shapes.input().ok_or("no input")?;
    // WEIGHTS=FILE.safetensors: the real weights instead of seeded random ones.
    let weights = match std::env::var_os("WEIGHTS") {
        Some(f) => Weights::load_safetensors(std::path::Path::new(&f), &net)?,
        None => Weights { layers },
    };
    let model = Model {
        name: path.clone(),
        net: net.clone(),
        weights,
        weights_origin: WeightsOrigin::SeededRandom(1),
        preprocess: Preprocess {
            input_w: ishape.w,
            input_h: ishape.h,
            mean_bgr: [0.0; 3],
            scale: 1.0,
            resize: ResizeMode::Whole,
        },
        labels: None,
        source: "profile".into(),
    };
    let tap = args
        .get(2)
        .cloned()
        .unwrap_or_else(|| net.layers.last().map(|l| l.tops[0].clone()).unwrap_or_default());
    let batch: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let threads: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(2);
    let iters: usize = args.get(5).map(|s| s.parse()).transpose()?.unwrap_or(30);
    if std::env::var_os("GEMM_CRATE").is_some() {
        // A/B aid: the convolutions on the `gemm` crate instead of our AVX-512 kernel.
        dejavu_engine::cpu::matmul::FORCE_FALLBACK
            .store(true, std::sync::atomic::Ordering::Relaxed);
    }
    let mut be = CpuBackend::new(&model, threads)?;
    let scale: f32 =
        std::env::var("INPUT_SCALE").ok().and_then(|v| v.parse().ok()).unwrap_or(1000.0);
    let x = rnd(batch * ishape.len()).iter().map(|v| v * scale).collect::<Vec<_>>();
    for _ in 0..3 {
        be.forward(&x, batch, &[&tap])?;
    }
    let mut times = Vec::new();
    for _ in 0..iters {
        let t = Instant::now();
        be.forward(&x, batch, &[&tap])?;
        times.push(t.elapsed().as_secs_f64() * 1e3 / batch as f64);
    }
    times.sort_by(f64::total_cmp);
    let med = times[times.len() / 2];
    let best = times[0];
    let fl = be.flops_per_image(&[&tap])? as f64;
    println!(
        "{path} tap {tap} batch {batch} threads {threads}: median {med:.3} ms/image, p90 {:.3}, min {best:.3}, {:.2} GFLOP/image, {:.1} GFLOP/s",
        times[times.len() * 9 / 10],
        fl / 1e9,
        fl / med / 1e6
    );
    if std::env::var_os("PROFILE_STEPS").is_some() {
        // Per-step median over `iters` profiled forwards (one forward is too noisy to read).
        let mut runs = Vec::with_capacity(iters);
        for _ in 0..iters {
            runs.push(be.profile_steps(&x, batch, &[&tap])?);
        }
        let (mut total, mut total_min) = (0.0, 0.0);
        for (s, (name, t0, gf0)) in
            runs.first().cloned().unwrap_or_default().into_iter().enumerate()
        {
            let mut ms: Vec<f64> = runs.iter().filter_map(|r| r.get(s).map(|t| t.1)).collect();
            ms.sort_by(f64::total_cmp);
            let m = ms.get(ms.len() / 2).copied().unwrap_or(f64::NAN);
            let lo = ms.first().copied().unwrap_or(f64::NAN);
            total += m;
            total_min += lo;
            let gf = if gf0 > 0.0 { gf0 * t0 / lo } else { 0.0 };
            println!("{name:48} {m:8.3} ms (min {lo:7.3})  {gf:7.1} GFLOP/s at min");
        }
        println!(
            "{:48} {total:8.3} ms (min {total_min:7.3}; sums of step medians / minima)",
            "total"
        );
    }
    Ok(())
}
