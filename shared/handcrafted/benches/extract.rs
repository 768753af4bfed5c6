//! Per-image extraction time of GIST, BoVW, VLAD and FV on one 640x480 image.
//!
//! `cargo bench -p dejavu-handcrafted --bench extract [-- RUNS]`
//!
//! Method: the image is a real photo (Gardens Point `day_left/Image000.jpg`, resized to 640x480)
//! when `../shared` (or `$DEJAVU_SHARED`) is present, else a synthetic textured 640x480 image.
//! Vocabularies of the full sizes (1024 words, PCA-80 + 256 centres, PCA-80 + 256 Gaussians) are
//! trained first on 8 other images with a small descriptor budget: their quality does not affect
//! the time, their sizes do. Each method is run 3 times to warm up, then RUNS times (default 20);
//! the median, minimum and 90th percentile wall times of `HandcraftedExtractor::describe` are
//! printed, with the CPU time per image summed over all threads (from `/proc/self/stat`, which
//! hardly grows when other processes compete for the cores), the dense-SIFT share and descriptor count for the encoded methods. Rayon uses
//! all cores (`RAYON_NUM_THREADS` to change). No other process is stopped: on a shared machine
//! the figures are noisy.

use std::path::PathBuf;
use std::time::Instant;

use dejavu_handcrafted::{
    DenseSift, HandcraftedExtractor, Method, TrainingParams, Vocabulary, bovw_encode,
    fisher_encode, vlad_encode,
};

fn shared_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("DEJAVU_SHARED") {
        return PathBuf::from(p);
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared")
}

fn synthetic(seed: u32) -> image::RgbImage {
    image::RgbImage::from_fn(640, 480, |x, y| {
        let (xf, yf) = (x as f32, y as f32);
        let s = seed as f32;
        let v = (xf * (0.05 + 0.01 * s)).sin()
            + (yf * 0.13 + xf * 0.02 * s).cos()
            + (((x / 13 + y / 7 + seed) % 5) as f32) * 0.3;
        let g = (100.0 + 40.0 * v).clamp(0.0, 255.0) as u8;
        image::Rgb([g, g, g])
    })
}

/// CPU time (user + system, all threads) of this process so far, in ms, from `/proc/self/stat`
/// (Linux; `None` elsewhere). Unlike wall time it hardly grows when other processes compete for
/// the cores.
fn cpu_ms() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks * 10.0) // USER_HZ = 100 on Linux
}

fn stats(mut t: Vec<f64>) -> (f64, f64, f64) {
    t.sort_by(f64::total_cmp);
    let at = |q: f64| t[((t.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.0), at(0.9))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let runs: usize = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(20);
    let gp = shared_dir().join("datasets/gardens_point_walking/day_left");
    let (img, training, source) = if gp.join("Image000.jpg").exists() {
        let load = |i: usize| -> Result<image::RgbImage, image::ImageError> {
            let im = image::open(gp.join(format!("Image{i:03}.jpg")))?;
            Ok(im.resize_exact(640, 480, image::imageops::FilterType::Triangle).to_rgb8())
        };
        let training = (1..9).map(|i| load(i * 20)).collect::<Result<Vec<_>, _>>()?;
        (load(0)?, training, format!("{}", gp.join("Image000.jpg").display()))
    } else {
        (
            (synthetic(0)),
            (1..9).map(synthetic).collect(),
            "synthetic 640x480 (../shared absent)".to_string(),
        )
    };
    println!(
        "image: {source}, 640x480; {} rayon threads; {runs} runs after 3 warm-up",
        rayon::current_num_threads()
    );
    let params = TrainingParams {
        max_descriptors: 20_000,
        kmeans_iters: 3,
        gmm_iters: 3,
        ..TrainingParams::default()
    };
    let hid = indicatif::ProgressBar::hidden();
    let sift = DenseSift::new(params.sift.clone());
    let mut stages = Vec::new();
    println!(
        "| method | dim | median ms | min ms | p90 ms | CPU ms/image (all threads) | dense SIFT median ms | descriptors |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    for m in Method::ALL {
        let vocab = if m.needs_vocabulary() {
            Some(Vocabulary::train_with(m, &training, &params, 1, &hid)?)
        } else {
            None
        };
        if let Some(v) = &vocab {
            let descs = sift.describe_rgb(&img)?;
            let time = |f: &dyn Fn()| {
                let s = Instant::now();
                for _ in 0..5 {
                    f();
                }
                s.elapsed().as_secs_f64() * 1e3 / 5.0
            };
            let line = match (v.pca(), v.kmeans(), v.gmm()) {
                (None, Some(k), _) => format!(
                    "{m}: assign+histogram {:.1} ms",
                    time(&|| drop(bovw_encode(&descs, k)))
                ),
                (Some(p), Some(k), _) => {
                    let r = p.project(&descs);
                    format!(
                        "{m}: PCA {:.1} ms, VLAD {:.1} ms",
                        time(&|| drop(p.project(&descs))),
                        time(&|| drop(vlad_encode(&r, k)))
                    )
                }
                (Some(p), None, Some(g)) => {
                    let r = p.project(&descs);
                    format!(
                        "{m}: PCA {:.1} ms, posteriors {:.1} ms, FV total {:.1} ms",
                        time(&|| drop(p.project(&descs))),
                        time(&|| drop(g.posteriors(&r))),
                        time(&|| drop(fisher_encode(&r, g)))
                    )
                }
                _ => String::new(),
            };
            stages.push(line);
        }
        let ex = HandcraftedExtractor::new(m, vocab)?;
        let mut t = Vec::with_capacity(runs);
        let mut cpu0 = None;
        for i in 0..runs + 3 {
            if i == 3 {
                cpu0 = cpu_ms();
            }
            let s = Instant::now();
            let v = ex.describe(&img)?;
            let dt = s.elapsed().as_secs_f64() * 1e3;
            assert_eq!(v.len(), m.dim());
            if i >= 3 {
                t.push(dt);
            }
        }
        let cpu = match (cpu0, cpu_ms()) {
            (Some(a), Some(b)) => format!("{:.1}", (b - a) / runs.max(1) as f64),
            _ => "-".into(),
        };
        let (med, min, p90) = stats(t);
        let (sift_ms, n) = if m.needs_vocabulary() {
            let mut ts = Vec::new();
            let mut n = 0;
            for _ in 0..runs.clamp(1, 10) {
                let s = Instant::now();
                n = sift.describe_rgb(&img)?.len() / 128;
                ts.push(s.elapsed().as_secs_f64() * 1e3);
            }
            (format!("{:.1}", stats(ts).0), n.to_string())
        } else {
            ("-".into(), "-".into())
        };
        println!(
            "| {m} | {} | {med:.1} | {min:.1} | {p90:.1} | {cpu} | {sift_ms} | {n} |",
            m.dim()
        );
    }
    println!();
    println!("encoding stages (mean of 5): {}", stages.join("; "));
    Ok(())
}
