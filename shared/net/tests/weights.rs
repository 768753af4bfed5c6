//! Weight files and the registry: safetensors and caffemodel loading, their mismatch errors,
//! the bundled model, model folders, and (when `../shared` is present) the real shared weights.

use std::path::{Path, PathBuf};

use dejavu_dataset::test_support::missing;

use dejavu_net::caffemodel::{encode_caffemodel, pb, weights_from_caffemodel};
use dejavu_net::{
    NetDef, NetError, SearchPath, Weights, WeightsOrigin, load_model, parse_prototxt,
};
use prost::Message;

const NET: &str = r#"
name: "small"
input: "data"
input_dim: 1 input_dim: 3 input_dim: 8 input_dim: 8
layer { name: "conv1" type: "Convolution" bottom: "data" top: "conv1" convolution_param { num_output: 4 kernel_size: 3 group: 1 } }
layer { name: "conv1/bn" type: "BatchNorm" bottom: "conv1" top: "conv1" batch_norm_param { eps: 0.001 } }
layer { name: "conv1/scale" type: "Scale" bottom: "conv1" top: "conv1" scale_param { bias_term: true } }
layer { name: "relu1" type: "ReLU" bottom: "conv1" top: "conv1" }
layer { name: "fc" type: "InnerProduct" bottom: "conv1" top: "fc" inner_product_param { num_output: 5 } }
"#;

fn small() -> NetDef {
    parse_prototxt(NET, Path::new("small.prototxt")).expect("parse")
}

fn random(net: &NetDef, seed: u64) -> Weights {
    let shapes = net.blob_shapes().expect("shapes");
    let mut w = Weights::seeded_random(net, &shapes, seed);
    // make every blob distinct so a mix-up shows
    for (k, t) in w.layers.values_mut().flatten().enumerate() {
        for (i, v) in t.data.iter_mut().enumerate() {
            *v += (k * 1000 + i) as f32 * 1e-3;
        }
    }
    w
}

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
fn caffemodel_round_trip_v2_and_v1() {
    let net = small();
    let shapes = net.blob_shapes().expect("shapes");
    let w = random(&net, 7);
    let bytes = encode_caffemodel(&net, &w);
    let back = weights_from_caffemodel(&bytes, Path::new("small.caffemodel"), &net, &shapes)
        .expect("decode");
    assert_eq!(back, w);

    // the same weights as legacy V1 `layers` records with 4-D num/channels/height/width blobs
    let v1 = pb::NetParameter {
        name: Some("small".into()),
        layer: vec![],
        layers: net
            .layers
            .iter()
            .filter_map(|l| {
                let blobs = w.layer(&l.name)?;
                Some(pb::V1LayerParameter {
                    name: Some(l.name.clone()),
                    r#type: Some(4),
                    layer: None,
                    blobs: blobs
                        .iter()
                        .map(|t| {
                            let mut d = vec![1i32; 4 - t.shape.len().min(4)];
                            d.extend(t.shape.iter().map(|&x| x as i32));
                            pb::BlobProto {
                                num: Some(d[0]),
                                channels: Some(d[1]),
                                height: Some(d[2]),
                                width: Some(d[3]),
                                data: t.data.clone(),
                                ..Default::default()
                            }
                        })
                        .collect(),
                })
            })
            .collect(),
    }
    .encode_to_vec();
    let back =
        weights_from_caffemodel(&v1, Path::new("v1.caffemodel"), &net, &shapes).expect("decode v1");
    assert_eq!(back, w);
}

#[test]
fn caffemodel_mismatch_is_a_clear_error() {
    let net = small();
    let shapes = net.blob_shapes().expect("shapes");
    let mut w = random(&net, 1);
    w.layers.remove("fc");
    let bytes = encode_caffemodel(&net, &w);
    let e = weights_from_caffemodel(&bytes, Path::new("m.caffemodel"), &net, &shapes)
        .expect_err("missing");
    assert!(matches!(e, NetError::MissingLayer { ref layer, .. } if layer == "fc"), "{e}");
    assert!(e.to_string().contains("m.caffemodel") && e.to_string().contains("'fc'"), "{e}");

    let mut w = random(&net, 1);
    if let Some(t) = w.layers.get_mut("conv1").and_then(|b| b.first_mut()) {
        t.shape = vec![4, 3, 2, 2];
        t.data.truncate(48);
    }
    let bytes = encode_caffemodel(&net, &w);
    let e = weights_from_caffemodel(&bytes, Path::new("m.caffemodel"), &net, &shapes)
        .expect_err("shape");
    let msg = e.to_string();
    assert!(
        msg.contains("conv1 blob 0")
            && msg.contains("[4, 3, 3, 3]")
            && msg.contains("[4, 3, 2, 2]"),
        "{msg}"
    );

    let mut w = random(&net, 1);
    if let Some(b) = w.layers.get_mut("fc") {
        b.pop();
    }
    let bytes = encode_caffemodel(&net, &w);
    let e = weights_from_caffemodel(&bytes, Path::new("m.caffemodel"), &net, &shapes)
        .expect_err("count");
    assert!(matches!(e, NetError::BlobCount { expected: 2, found: 1, .. }), "{e}");

    let e =
        weights_from_caffemodel(b"\xff\xff\xff garbage", Path::new("g.caffemodel"), &net, &shapes)
            .expect_err("garbage");
    assert!(matches!(e, NetError::WeightsFormat { .. }), "{e}");
}

fn to_safetensors(entries: &[(&str, Vec<usize>, Vec<f32>)]) -> Vec<u8> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = entries
        .iter()
        .map(|(n, s, d)| {
            (n.to_string(), s.clone(), d.iter().flat_map(|v| v.to_le_bytes()).collect())
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
        .iter()
        .map(|(n, s, d)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), d)
                    .expect("view"),
            )
        })
        .collect();
    safetensors::serialize(views, None).expect("serialize")
}

fn full_entries() -> Vec<(&'static str, Vec<usize>, Vec<f32>)> {
    vec![
        ("conv1.weight", vec![4, 3, 3, 3], vec![0.5; 108]),
        ("conv1.bias", vec![4], vec![0.1; 4]),
        ("conv1.bn.mean", vec![4], vec![1.0; 4]),
        ("conv1.bn.inv_std", vec![4], vec![2.0; 4]),
        ("conv1.bn.gamma", vec![4], vec![3.0; 4]),
        ("conv1.bn.beta", vec![4], vec![4.0; 4]),
        ("fc.weight", vec![5, 144], vec![0.25; 720]),
        ("fc.bias", vec![5], vec![0.0; 5]),
    ]
}

#[test]
fn safetensors_names_batchnorm_mapping_and_errors() {
    let net = small();
    let shapes = net.blob_shapes().expect("shapes");
    let file = Path::new("w.safetensors");
    let w = Weights::from_safetensors(&to_safetensors(&full_entries()), file, &net, &shapes)
        .expect("load");
    let bn = w.layer("conv1/bn").expect("bn");
    // variance = 1/inv_std^2 - eps, so (x - mean) / sqrt(var + eps) = (x - mean) * inv_std
    let var = bn[1].data[0];
    assert!((1.0 / (var + 0.001).sqrt() - 2.0).abs() < 1e-5, "var {var}");
    assert_eq!(bn[2].data, vec![1.0]);
    let sc = w.layer("conv1/scale").expect("scale");
    assert_eq!((sc[0].data[0], sc[1].data[0]), (3.0, 4.0));
    w.validate(&net, &shapes, file).expect("valid");

    let mut e = full_entries();
    e.retain(|(n, _, _)| *n != "fc.bias");
    let err =
        Weights::from_safetensors(&to_safetensors(&e), file, &net, &shapes).expect_err("missing");
    let msg = err.to_string();
    assert!(
        matches!(err, NetError::MissingTensor { .. })
            && msg.contains("w.safetensors")
            && msg.contains("fc.bias"),
        "{msg}"
    );

    let mut e = full_entries();
    e[6] = ("fc.weight", vec![5, 100], vec![0.0; 500]);
    let err =
        Weights::from_safetensors(&to_safetensors(&e), file, &net, &shapes).expect_err("shape");
    let msg = err.to_string();
    assert!(
        msg.contains("fc.weight") && msg.contains("[5, 144]") && msg.contains("[5, 100]"),
        "{msg}"
    );

    let mut e = full_entries();
    e[1] = ("conv1.bias", vec![4], vec![0.1, f32::NAN, 0.0, 0.0]);
    let err = Weights::from_safetensors(&to_safetensors(&e), file, &net, &shapes).expect_err("nan");
    assert!(err.to_string().contains("not finite"), "{err}");

    let err = Weights::from_safetensors(b"not a safetensors file", file, &net, &shapes)
        .expect_err("garbage");
    assert!(matches!(err, NetError::WeightsFormat { .. }), "{err}");
}

#[test]
fn bundled_squeezenet_loads_anywhere() {
    let m = load_model("squeezenet", &SearchPath::default()).expect("bundled");
    assert!(m.is_pretrained());
    assert_eq!((m.preprocess.input_w, m.preprocess.input_h), (227, 227));
    assert_eq!(m.weights.num_params(), 1_235_496);
    let labels = m.labels.as_ref().expect("labels");
    assert_eq!(labels.len(), 1000);
    assert_eq!(labels[281], "tabby, tabby cat");
}

#[test]
fn architecture_only_models_get_labelled_random_weights() {
    let m = load_model("alexnet", &SearchPath::default()).expect("alexnet");
    assert!(matches!(m.weights_origin, WeightsOrigin::SeededRandom(_)));
    assert!(m.weights_label().contains("RANDOM"));
    let shapes = m.net.blob_shapes().expect("shapes");
    m.weights.validate(&m.net, &shapes, Path::new("random")).expect("random weights fit");
    assert_eq!(m.weights.num_params(), 60_965_224);
    let e = load_model("no-such-model", &SearchPath::default()).expect_err("unknown");
    assert!(
        e.to_string().contains("no-such-model") && e.to_string().contains("squeezenet-places365"),
        "{e}"
    );
}

#[test]
fn model_folder_with_caffemodel_labels_and_metadata() {
    let dir = tempfile::tempdir().expect("tempdir");
    let net = small();
    let w = random(&net, 3);
    std::fs::write(dir.path().join("deploy.prototxt"), NET).expect("write");
    std::fs::write(dir.path().join("small.caffemodel"), encode_caffemodel(&net, &w))
        .expect("write");
    std::fs::write(dir.path().join("labels.txt"), "/a/airfield 0\n/b/bakery/shop 1\n")
        .expect("write");
    std::fs::write(
        dir.path().join("model.json"),
        r#"{"mean_bgr": [1, 2, 3], "scale": 0.5, "resize": "center-crop"}"#,
    )
    .expect("write");
    let m = load_model(dir.path().to_str().expect("utf8"), &SearchPath::default()).expect("folder");
    assert_eq!(m.weights, w);
    assert_eq!(m.labels, Some(vec!["airfield".to_string(), "bakery/shop".to_string()]));
    assert_eq!(m.preprocess.mean_bgr, [1.0, 2.0, 3.0]);
    assert_eq!(m.preprocess.scale, 0.5);
    assert_eq!((m.preprocess.input_w, m.preprocess.input_h), (8, 8));

    std::fs::write(dir.path().join("model.json"), r#"{"scale": "big"}"#).expect("write");
    let e =
        load_model(dir.path().to_str().expect("utf8"), &SearchPath::default()).expect_err("meta");
    assert!(e.to_string().contains("model.json"), "{e}");
}

#[test]
fn shared_weights_load_through_the_search_path() {
    let Some(dir) = shared_models() else { return };
    let sp = SearchPath::only(std::slice::from_ref(&dir));
    let g = load_model("googlenet", &sp).expect("the model loads");
    assert!(g.is_pretrained(), "{}", g.source);
    assert_eq!(g.weights.num_params(), 6_998_552);
    assert_eq!((g.preprocess.input_w, g.labels.as_ref().map(Vec::len)), (224, Some(1000)));
    let p = load_model("squeezenet-places365", &sp).expect("the model loads");
    assert!(p.is_pretrained(), "{}", p.source);
    assert_eq!(p.preprocess.scale, 1.0 / 255.0);
    assert_eq!(p.labels.as_ref().map(Vec::len), Some(365));
    // 921517 manifest parameters; inv_std becomes variance and each BatchNorm gains a scale factor
    let bn_layers = p.net.layers.iter().filter(|l| l.kind.type_name() == "BatchNorm").count();
    assert_eq!(bn_layers, 25);
    assert_eq!(p.weights.num_params(), 921_517 + bn_layers);
    let shapes = p.net.blob_shapes().expect("shapes");
    assert_eq!(shapes.blob("conv10").map(|s| (s.c, s.h, s.w)), Some((365, 13, 13)));
}
