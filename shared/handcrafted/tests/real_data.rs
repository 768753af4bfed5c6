//! End-to-end sanity on real images from `../shared` (skipped, with a message, when absent;
//! failed under `DEJAVU_REQUIRE_DATA=1`):
//! Gardens Point day_right queries against day_left references (same light, lateral shift).
//! Vocabularies are trained on Corridor, a different dataset, so no query is ever a training image.

mod common;

use std::path::{Path, PathBuf};

use common::missing;
use dejavu_handcrafted::{HandcraftedExtractor, Method, TrainingParams, Vocabulary};

fn shared() -> Option<PathBuf> {
    let p = std::env::var_os("DEJAVU_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared"));
    let ok = p.join("datasets/gardens_point_walking/day_left/Image000.jpg").exists()
        && p.join("datasets/vprbench_corridor/ref/0000000.jpg").exists();
    if !ok {
        missing(&format!("../shared datasets not found at {} (set DEJAVU_SHARED)", p.display()));
    }
    ok.then_some(p)
}

fn load(p: &Path) -> image::RgbImage {
    image::open(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())).to_rgb8()
}

/// Fraction of day_right queries (every 10th frame) whose nearest day_left reference is within
/// the dataset's +-2 frame tolerance.
fn recall_at_1(ex: &HandcraftedExtractor, root: &Path) -> f32 {
    let gp = root.join("datasets/gardens_point_walking");
    let frames: Vec<usize> = (0..200).step_by(10).collect();
    let describe = |side: &str, i: usize| {
        ex.describe(&load(&gp.join(format!("{side}/Image{i:03}.jpg")))).expect("describe")
    };
    let refs: Vec<Vec<f32>> = frames.iter().map(|&i| describe("day_left", i)).collect();
    let mut hits = 0;
    for (qi, &i) in frames.iter().enumerate() {
        let q = describe("day_right", i);
        let best = refs
            .iter()
            .enumerate()
            .map(|(j, r)| (j, r.iter().zip(&q).map(|(a, b)| (a - b) * (a - b)).sum::<f32>()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|x| x.0);
        hits += usize::from(best == Some(qi));
    }
    hits as f32 / frames.len() as f32
}

#[test]
fn gardens_point_day_right_finds_day_left() {
    let Some(root) = shared() else { return };
    let gist = HandcraftedExtractor::new(Method::Gist, None).expect("gist");
    let r = recall_at_1(&gist, &root);
    eprintln!("gist recall@1 = {r}");
    assert!(r >= 0.25, "gist recall@1 {r} (chance is 0.05)");
    let training: Vec<PathBuf> = (0..111)
        .step_by(4)
        .map(|i| root.join(format!("datasets/vprbench_corridor/ref/{i:07}.jpg")))
        .collect();
    let params = TrainingParams { max_descriptors: 30_000, ..TrainingParams::default() };
    let hid = indicatif::ProgressBar::hidden();
    for m in [Method::Vlad, Method::Fv] {
        let vocab = Vocabulary::train_from_paths(m, &training, &params, 1, &hid).expect("train");
        let ex = HandcraftedExtractor::new(m, Some(vocab)).expect("extractor");
        let r = recall_at_1(&ex, &root);
        eprintln!("{m} recall@1 = {r}");
        assert!(r >= 0.7, "{m} recall@1 {r} (chance is 0.05)");
    }
}
