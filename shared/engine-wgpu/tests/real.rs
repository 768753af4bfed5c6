//! The wgpu backend on real weights and real images, on a software adapter (Mesa lavapipe):
//! SqueezeNet v1.1 on the golden input of `../shared/models` (pool10 and prob against the
//! independent numpy reference, and against the CPU backend), and descriptors of 20 real
//! corridor frames whose nearest neighbours must be the same from both backends.
//! Skips with a printed reason when `../shared` (golden files, Places weights) or the bundled
//! frames are absent, or when no software adapter exists at all.

use std::path::{Path, PathBuf};

use dejavu_engine::{Backend, CpuBackend, l2_normalize};
mod common;
use common::{choice, have_adapter, missing, rel_err};
use dejavu_engine_wgpu::WgpuBackend;
use dejavu_net::{Model, WeightsOrigin};

fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn shared_models() -> Option<PathBuf> {
    let p = std::env::var_os("DEJAVU_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace().join("../shared"))
        .join("models");
    if p.is_dir() {
        Some(p)
    } else {
        missing(&format!(
            "{} not found (../shared beside the repository, or set DEJAVU_SHARED)",
            p.display()
        ));
        None
    }
}

/// A model from the registry (bundled SqueezeNet; other weights through the search path).
fn registry(name: &str) -> Model {
    dejavu_net::load_model(name, &dejavu_net::SearchPath::standard(&[], "test"))
        .expect("registry model")
}

/// A little-endian f32 `.npy` file's values.
fn npy(path: &Path) -> Vec<f32> {
    let b = std::fs::read(path).expect("npy file");
    assert_eq!(b.get(..6), Some(&b"\x93NUMPY"[..]), "{}: not an npy file", path.display());
    let (hlen, start) = if b[6] == 1 {
        (u16::from_le_bytes([b[8], b[9]]) as usize, 10)
    } else {
        (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12)
    };
    let header = String::from_utf8_lossy(&b[start..start + hlen]);
    assert!(
        header.contains("'<f4'") && header.contains("'fortran_order': False"),
        "{}: expected C-order <f4, header {header}",
        path.display()
    );
    b[start + hlen..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

#[test]
fn squeezenet_golden_input_matches_reference_and_cpu() {
    let Some(models) = shared_models() else { return };
    if !have_adapter() {
        return;
    }
    let dir = models.join("squeezenet_v1.1_imagenet");
    let m = registry("squeezenet");
    let x = npy(&dir.join("golden/cat_input_bgr_meansub.npy"));
    let mut gpu = WgpuBackend::new(&m, choice()).expect("wgpu backend");
    let got = gpu.forward(&x, 1, &["pool10", "prob"]).expect("gpu forward");
    let mut cpu = CpuBackend::new(&m, 2).expect("cpu backend");
    let cpu_out = cpu.forward(&x, 1, &["pool10", "prob"]).expect("cpu forward");
    for (k, name) in ["pool10", "prob"].iter().enumerate() {
        let want = npy(&dir.join(format!("golden/cat_{name}.npy")));
        let e = rel_err(&got[k], &want);
        let ec = rel_err(&got[k], &cpu_out[k]);
        eprintln!("squeezenet {name}: rel L2 vs golden {e:.2e}, vs cpu {ec:.2e}");
        assert!(e <= 1e-4, "{name}: relative L2 error vs golden {e:.3e} > 1e-4");
        assert!(ec <= 1e-4, "{name}: relative L2 error vs cpu {ec:.3e} > 1e-4");
    }
    let prob = &got[1];
    let top = prob.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map(|(i, _)| i);
    assert_eq!(top, Some(281), "cat.jpg: top class must be 281 (tabby)");
    if let Some(t) = gpu.last_timings() {
        eprintln!("squeezenet batch 1 on {}: wall {:?}, device {:?}", gpu.name(), t.wall, t.device);
    }
}

/// Whole-image resize to 227 x 227 (bilinear), BGR, mean subtracted, C x H x W.
fn preprocess(path: &Path) -> Vec<f32> {
    let img = image::open(path).expect("frame decodes").to_rgb8();
    let img = image::imageops::resize(&img, 227, 227, image::imageops::FilterType::Triangle);
    let mean = [104.0f32, 117.0, 123.0];
    let mut out = vec![0.0f32; 3 * 227 * 227];
    for (x, y, p) in img.enumerate_pixels() {
        for c in 0..3 {
            // BGR channel c takes RGB channel 2 - c.
            out[(c * 227 + y as usize) * 227 + x as usize] = f32::from(p[2 - c]) - mean[c];
        }
    }
    out
}

fn nearest(q: &[f32], refs: &[Vec<f32>]) -> usize {
    let d = |r: &[f32]| q.iter().zip(r).map(|(a, b)| f64::from(a - b).powi(2)).sum::<f64>();
    (0..refs.len()).min_by(|&a, &b| d(&refs[a]).total_cmp(&d(&refs[b]))).unwrap_or(0)
}

#[test]
fn corridor_descriptors_give_the_same_nearest_neighbours() {
    let frames = workspace().join("data/corridor");
    if !frames.join("ref").is_dir() || !frames.join("query").is_dir() {
        missing(&format!("{} (bundled corridor frames) not found", frames.display()));
        return;
    }
    if !have_adapter() {
        return;
    }
    // The bundled SqueezeNet and the bundled frames: needs nothing beside the repository.
    let m = registry("squeezenet");
    // 10 reference and 10 query frames spread over the sequence.
    let pick = |sub: &str| -> Vec<PathBuf> {
        (0..10).map(|i| frames.join(sub).join(format!("{:07}.jpg", i * 11))).collect()
    };
    let (refs, queries) = (pick("ref"), pick("query"));
    let input: Vec<f32> = refs.iter().chain(&queries).flat_map(|p| preprocess(p)).collect();
    let taps = ["fire9/concat", "pool10"];
    let mut gpu = WgpuBackend::new(&m, choice()).expect("wgpu backend");
    let mut cpu = CpuBackend::new(&m, 2).expect("cpu backend");
    let mut g = Vec::new();
    for chunk in input.chunks(10 * 3 * 227 * 227) {
        let out = gpu.forward(chunk, 10, &taps).expect("gpu forward");
        g.push(out);
    }
    let c = cpu.forward(&input, 20, &taps).expect("cpu forward");
    for (t, name) in taps.iter().enumerate() {
        let gl: Vec<f32> = g.iter().flat_map(|o| o[t].iter().copied()).collect();
        let dim = gl.len() / 20;
        let rows = |v: &[f32]| -> Vec<Vec<f32>> {
            v.chunks_exact(dim)
                .map(|r| {
                    let mut r = r.to_vec();
                    l2_normalize(&mut r);
                    r
                })
                .collect()
        };
        let (gr, cr) = (rows(&gl), rows(&c[t]));
        let e = rel_err(&gl, &c[t]);
        let nn_g: Vec<usize> = gr[10..].iter().map(|q| nearest(q, &gr[..10])).collect();
        let nn_c: Vec<usize> = cr[10..].iter().map(|q| nearest(q, &cr[..10])).collect();
        eprintln!(
            "corridor {name} ({dim}-d): rel L2 {e:.2e}; nearest refs gpu {nn_g:?} cpu {nn_c:?}"
        );
        assert!(e <= 1e-4, "{name}: relative L2 error {e:.3e} > 1e-4");
        assert_eq!(nn_g, nn_c, "{name}: nearest neighbours differ between backends");
    }
}

#[test]
fn places365_squeezenet_batchnorm_leaky_relu_matches_cpu() {
    // Conv + BatchNorm + Scale + leaky ReLU 0.55 after every convolution: the fused epilogue on
    // real weights. Research-use weights live only in ../shared.
    let m = registry("squeezenet-places365");
    if !matches!(m.weights_origin, WeightsOrigin::Pretrained(_)) {
        missing(&format!("squeezenet-places365 weights not found ({})", m.source));
        return;
    }
    let frames = workspace().join("data/corridor/ref");
    if !frames.is_dir() {
        missing(&format!("{} (bundled corridor frames) not found", frames.display()));
        return;
    }
    if !have_adapter() {
        return;
    }
    let (w, h) = (m.preprocess.input_w, m.preprocess.input_h);
    let img = image::open(frames.join("0000000.jpg")).expect("frame decodes").to_rgb8();
    let img =
        image::imageops::resize(&img, w as u32, h as u32, image::imageops::FilterType::Triangle);
    let mut x = vec![0.0f32; 3 * w * h];
    for (px, py, p) in img.enumerate_pixels() {
        for c in 0..3 {
            x[(c * h + py as usize) * w + px as usize] =
                (f32::from(p[2 - c]) - m.preprocess.mean_bgr[c]) * m.preprocess.scale;
        }
    }
    let taps: Vec<String> = m
        .net
        .layers
        .iter()
        .rev()
        .filter(|l| l.tops.first().is_some_and(|t| t.contains("concat") || t.contains("pool")))
        .take(2)
        .filter_map(|l| l.tops.first().cloned())
        .collect();
    let taps: Vec<&str> = taps.iter().map(String::as_str).collect();
    let mut gpu = WgpuBackend::new(&m, choice()).expect("wgpu backend");
    let mut cpu = CpuBackend::new(&m, 2).expect("cpu backend");
    let g = gpu.forward(&x, 1, &taps).expect("gpu forward");
    let c = cpu.forward(&x, 1, &taps).expect("cpu forward");
    for ((t, a), b) in taps.iter().zip(&g).zip(&c) {
        let e = rel_err(a, b);
        eprintln!("squeezenet-places365 {t}: {} values, rel L2 vs cpu {e:.2e}", a.len());
        assert!(e <= 1e-4, "{t}: relative L2 error {e:.3e} > 1e-4");
    }
}
