//! Every prototxt shipped in `../shared/models` parses and infers shapes; AlexNet gives the
//! paper's Table II. Skips with a printed reason when `../shared` is absent (fails under
//! `DEJAVU_REQUIRE_DATA=1`).

use std::path::PathBuf;

use dejavu_dataset::test_support::missing;
use dejavu_net::prototxt::load_prototxt;

fn shared_models() -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/models");
    if p.is_dir() {
        Some(p)
    } else {
        missing(&format!("{} (../shared beside the repository)", p.display()));
        None
    }
}

#[test]
fn all_shared_prototxts_parse() {
    let Some(dir) = shared_models() else { return };
    let mut files = Vec::new();
    for sub in ["prototxt", "squeezenet_v1.1_imagenet", "bvlc_googlenet_imagenet"] {
        let Ok(rd) = std::fs::read_dir(dir.join(sub)) else { continue };
        for e in rd.flatten() {
            if e.path().extension().is_some_and(|x| x == "prototxt") {
                files.push(e.path());
            }
        }
    }
    assert!(files.len() >= 7, "found only {files:?}");
    for f in &files {
        let net = load_prototxt(f).expect("the prototxt parses");
        let shapes = net.blob_shapes().expect("the net's blob shapes resolve");
        assert!(!shapes.tap_names().is_empty());
        eprintln!("{}: {} layers, ok", f.display(), net.layers.len());
    }
}

#[test]
fn alexnet_table_ii() {
    let Some(dir) = shared_models() else { return };
    let expected = [
        ("conv1", 290400),
        ("pool1", 69984),
        ("conv2", 186624),
        ("pool2", 43264),
        ("conv3", 64896),
        ("conv4", 64896),
        ("conv5", 43264),
        ("pool5", 9216),
        ("fc6", 4096),
        ("fc7", 4096),
    ];
    for (file, fc8) in [
        ("bvlc_alexnet.prototxt", 1000),
        ("bvlc_reference_caffenet.prototxt", 1000),
        ("places365_alexnet.prototxt", 365),
    ] {
        let net = load_prototxt(&dir.join("prototxt").join(file)).expect("the prototxt parses");
        let s = net.blob_shapes().expect("the net's blob shapes resolve");
        for (layer, dim) in expected.iter().chain(std::iter::once(&("fc8", fc8))) {
            let shape = s.layer_output(layer).unwrap_or_else(|| panic!("{file}: no layer {layer}"));
            assert_eq!(shape.len(), *dim, "{file}: {layer} is {shape}");
        }
    }
}

#[test]
fn golden_taps_resolve() {
    let Some(dir) = shared_models() else { return };
    let g = load_prototxt(&dir.join("bvlc_googlenet_imagenet/deploy.prototxt"))
        .expect("the prototxt parses");
    let gs = g.blob_shapes().expect("the net's blob shapes resolve");
    for (tap, c, h) in
        [("pool5/7x7_s1", 1024, 1), ("inception_4c/output", 512, 14), ("prob", 1000, 1)]
    {
        let t = gs.resolve_tap(&g, tap).expect("the tap resolves");
        assert_eq!((t.shape.c, t.shape.h), (c, h), "{tap}");
    }
    let s = load_prototxt(&dir.join("squeezenet_v1.1_imagenet/deploy.prototxt"))
        .expect("the prototxt parses");
    let ss = s.blob_shapes().expect("the net's blob shapes resolve");
    for (tap, c, h) in [("fire6/concat", 384, 14), ("pool10", 1000, 1), ("conv10", 1000, 14)] {
        let t = ss.resolve_tap(&s, tap).expect("the tap resolves");
        assert_eq!((t.shape.c, t.shape.h), (c, h), "{tap}");
    }
}
