//! Real images through the real preprocessing path (decode, Pillow-compatible resize, BGR, mean,
//! scale) and the CPU backend: cat.jpg is a tabby / tiger cat for both ImageNet networks, and the
//! Places365 SqueezeNet ranks each scene photo's class in its top 5. Also the descriptors of the
//! Extractor: unit length, finite. Skips, saying so, when `../shared` is absent.

mod common;

use std::path::PathBuf;

use common::shared_models;

use dejavu_engine::{Backend, CpuBackend, Extractor, top_k};
use dejavu_image::Preprocessor;
use dejavu_net::Model;
use dejavu_net::registry::{SearchPath, load_model};

fn model(name: &str, models: &std::path::Path) -> Model {
    let m = load_model(name, &SearchPath::only(&[models.to_path_buf()]))
        .unwrap_or_else(|e| panic!("{name}: {e}"));
    assert!(m.is_pretrained(), "{name}: pretrained weights not found ({})", m.source);
    m
}

/// Top-5 (label, probability) of each image.
fn classify(m: &Model, images: &[PathBuf]) -> Vec<Vec<(String, f32)>> {
    let mut pre = Preprocessor::new(m.preprocess.clone()).expect("preprocessor");
    let n = pre.input_len();
    let mut input = vec![0.0; n * images.len()];
    for (p, out) in images.iter().zip(input.chunks_exact_mut(n)) {
        let img = dejavu_image::load_rgb(p).expect("the image decodes");
        pre.run(&img, out).expect("preprocess");
    }
    let last = m.net.layers.last().and_then(|l| l.tops.first()).expect("last blob").clone();
    let mut be = CpuBackend::new(m, 2).expect("plan");
    let out = be.forward(&input, images.len(), &[&last]).expect("forward");
    let labels = m.labels.as_ref().expect("labels");
    let classes = out[0].len() / images.len();
    out[0]
        .chunks_exact(classes)
        .map(|p| {
            top_k(p, 5)
                .into_iter()
                .map(|(i, v)| (labels.get(i).cloned().unwrap_or_default(), v))
                .collect()
        })
        .collect()
}

#[test]
fn cat_is_a_tabby_or_tiger_cat() {
    let Some(models) = shared_models() else { return };
    let cat = models.join("images/cat.jpg");
    for name in ["squeezenet", "googlenet"] {
        let mut m = model(name, &models);
        // The golden outputs and the reference top classes come from a centre crop.
        m.preprocess.resize = dejavu_net::ResizeMode::CenterCrop;
        let top = &classify(&m, std::slice::from_ref(&cat))[0];
        println!("{name}: {top:?}");
        let (label, p) = &top[0];
        assert!(
            label.contains("tabby") || label.contains("tiger cat"),
            "{name}: top-1 is {label} ({p})"
        );
    }
}

#[test]
fn places365_scenes_in_top5() {
    let Some(models) = shared_models() else { return };
    let m = model("squeezenet-places365", &models);
    let cases: [(&str, &[&str]); 6] = [
        ("aquarium", &["aquarium"]),
        ("bakery", &["bakery/shop", "bakery"]),
        ("city", &["skyscraper"]),
        ("paris", &["tower"]),
        ("ruins", &["ruin", "village"]),
        ("mountains", &["mountain path", "mountain_path"]),
    ];
    let paths: Vec<PathBuf> =
        cases.iter().map(|(f, _)| models.join(format!("images/{f}.jpg"))).collect();
    let tops = classify(&m, &paths);
    for ((file, want), top) in cases.iter().zip(&tops) {
        println!("{file}: {top:?}");
        assert!(
            top.iter().any(|(l, _)| want.iter().any(|w| l.contains(w))),
            "{file}.jpg: none of {want:?} in the top 5 {top:?}"
        );
    }
}

#[test]
fn extractor_descriptors_are_unit_length() {
    let Some(models) = shared_models() else { return };
    let m = model("squeezenet", &models);
    let be = CpuBackend::new(&m, 2).expect("plan");
    let mut ex = Extractor::new(m, Box::new(be));
    let imgs: Vec<_> = ["cat.jpg", "fish-bike.jpg"]
        .iter()
        .map(|f| dejavu_image::load_rgb(&models.join("images").join(f)).expect("decode"))
        .collect();
    let layers = vec!["pool5".to_string(), "conv10".to_string()];
    let d = ex.describe(&imgs, &layers).expect("describe");
    assert_eq!(d.len(), 2);
    assert_eq!((d[0].rows(), d[0].dim), (2, 256 * 14 * 14));
    assert_eq!((d[1].rows(), d[1].dim), (2, 1000 * 14 * 14));
    for desc in &d {
        for r in 0..desc.rows() {
            let row = desc.row(r).expect("row");
            let norm: f64 = row.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>().sqrt();
            assert!((norm - 1.0).abs() < 1e-5, "{} row {r}: norm {norm}", desc.layer);
        }
    }
    // Different images, different descriptors.
    let dot: f32 =
        d[0].row(0).expect("r").iter().zip(d[0].row(1).expect("r")).map(|(a, b)| a * b).sum();
    assert!(dot < 0.99, "cat and fish-bike pool5 cosine {dot}");
    let e = ex.describe(&imgs, &["nope".to_string()]).expect_err("unknown layer").to_string();
    assert!(e.contains("nope") && e.contains("fire9/concat"), "{e}");
}
