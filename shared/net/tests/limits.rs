//! Hostile definitions and weight files are refused with an error naming the file and the
//! problem, never a panic, an abort on allocation or a stack overflow (`docs/LIMITS.md`).
//! Inputs the fuzz harness (`scripts/fuzz.sh`) found crashing are kept here as regressions.

use std::path::Path;

use dejavu_net::caffemodel::{mean_from_binaryproto, pb, weights_from_caffemodel};
use dejavu_net::limits::{
    MAX_BLOB_VALUES, MAX_PARAM_VALUE, MAX_PROTOTXT_BYTES, MAX_PROTOTXT_DEPTH,
    MAX_SAFETENSORS_HEADER, MAX_WEIGHTS_BYTES,
};
use dejavu_net::shapes::{conv_out, pool_out};
use dejavu_net::{NetDef, NetError, RoundMode, Weights, load_prototxt, parse_prototxt};
use prost::Message;

const FILE: &str = "hostile.prototxt";

fn parse(text: &str) -> Result<NetDef, NetError> {
    parse_prototxt(text, Path::new(FILE))
}

/// Parse and infer shapes as loading does; the error text.
fn load_err(text: &str) -> String {
    let e = parse(text)
        .and_then(|n| n.blob_shapes().map(|_| ()).map_err(|e| e.in_file(FILE)))
        .expect_err("hostile definition accepted");
    let msg = e.to_string();
    assert!(msg.contains(FILE), "error does not name the file: {msg}");
    msg
}

fn net_with_input(c: &str, h: &str, w: &str, rest: &str) -> String {
    format!("input: \"data\"\ninput_dim: 1 input_dim: {c} input_dim: {h} input_dim: {w}\n{rest}")
}

#[test]
fn deep_nesting_is_refused_without_recursing() {
    let deep = "a { ".repeat(200_000);
    let msg = load_err(&deep);
    assert!(msg.contains("nested more than") && msg.contains(":1:"), "{msg}");
    // the limit is far above what real definitions use
    let ok = format!("{}{}", "a { ".repeat(MAX_PROTOTXT_DEPTH), "} ".repeat(MAX_PROTOTXT_DEPTH));
    parse(&format!("{}\n{ok}", net_with_input("3", "4", "4", ""))).expect("64 levels parse");
    let too_deep = format!("{}{}", "a < ".repeat(MAX_PROTOTXT_DEPTH + 1), "> ".repeat(65));
    assert!(load_err(&too_deep).contains("nested"));
}

#[test]
fn integers_past_the_limit_are_refused_by_name() {
    for v in ["18446744073709551615", &(MAX_PARAM_VALUE + 1).to_string()] {
        let msg = load_err(&net_with_input("3", v, "4", ""));
        assert!(msg.contains("input_dim") && msg.contains("limit"), "{msg}");
    }
    let conv = |field: &str| {
        net_with_input(
            "3",
            "8",
            "8",
            &format!(
                "layer {{ name: \"c\" type: \"Convolution\" bottom: \"data\" top: \"c\" convolution_param {{ num_output: 2 kernel_size: 3 {field} }} }}"
            ),
        )
    };
    for field in ["pad: 9223372036854775808", "stride: 18446744073709551615", "group: 16777217"] {
        let msg = load_err(&conv(field));
        assert!(msg.contains("'c'") && msg.contains("limit"), "{field}: {msg}");
    }
    // too big to be a usize at all
    let msg = load_err(&conv("pad: 99999999999999999999999"));
    assert!(msg.contains("non-negative integer"), "{msg}");
}

#[test]
fn blobs_larger_than_the_limit_are_refused_before_any_allocation() {
    let m = MAX_PARAM_VALUE.to_string();
    // 3 x 2^24 x 2^24 values (2^49.6): overflows nothing but is far past the blob limit
    let msg = load_err(&net_with_input("3", &m, &m, ""));
    assert!(msg.contains("values per image") && msg.contains("data"), "{msg}");
    // each value in range, the product past the limit after a convolution
    let side = (1usize << 13).to_string();
    let msg = load_err(&net_with_input(
        "3",
        &side,
        &side,
        "layer { name: \"wide\" type: \"Convolution\" bottom: \"data\" top: \"wide\" convolution_param { num_output: 4096 kernel_size: 1 } }",
    ));
    assert!(msg.contains("'wide'") && msg.contains(&MAX_BLOB_VALUES.to_string()), "{msg}");
    // channels of a concat add up past the limit
    let mut cat = String::from(
        "layer { name: \"big\" type: \"Convolution\" bottom: \"data\" top: \"big\" convolution_param { num_output: 16777216 kernel_size: 1 } }\nlayer { name: \"cat\" type: \"Concat\" top: \"cat\"",
    );
    for _ in 0..64 {
        cat.push_str(" bottom: \"big\"");
    }
    cat.push_str(" }");
    let msg = load_err(&net_with_input("1", "4", "4", &cat));
    assert!(msg.contains("values per image"), "{msg}");
}

#[test]
fn learned_tensors_larger_than_the_limit_are_refused() {
    // an inner product of 2^24 outputs over a 4096-value input: 2^36 weights
    let msg = load_err(&net_with_input(
        "4096",
        "1",
        "1",
        "layer { name: \"fc\" type: \"InnerProduct\" bottom: \"data\" top: \"fc\" inner_product_param { num_output: 16777216 } }",
    ));
    assert!(msg.contains("'fc'") && msg.contains("learned parameters"), "{msg}");
    let msg = load_err(&net_with_input(
        "4096",
        "8",
        "8",
        "layer { name: \"k\" type: \"Convolution\" bottom: \"data\" top: \"k\" convolution_param { num_output: 65536 kernel_size: 8 } }",
    ));
    assert!(msg.contains("'k'") && msg.contains("learned parameters"), "{msg}");
}

#[test]
fn shape_arithmetic_is_checked() {
    assert!(conv_out(usize::MAX, 3, 1, usize::MAX).is_err());
    assert!(conv_out(usize::MAX - 1, 3, 1, 1).is_err(), "input + 2 pad overflows");
    assert!(pool_out(usize::MAX, 2, 1, 1, RoundMode::Ceil).is_err());
    assert_eq!(conv_out(usize::MAX, 1, 1, 0), Ok(usize::MAX));
    assert_eq!(conv_out(227, 11, 4, 0), Ok(55));
}

#[test]
fn oversized_prototxt_text_and_files_are_refused() {
    let big = " ".repeat(MAX_PROTOTXT_BYTES + 1);
    assert!(matches!(parse(&big), Err(NetError::TooLarge { .. })));
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("huge.prototxt");
    let f = std::fs::File::create(&p).expect("create");
    f.set_len(MAX_PROTOTXT_BYTES as u64 + 1).expect("sparse file");
    let e = load_prototxt(&p).expect_err("huge file accepted");
    assert!(matches!(e, NetError::TooLarge { .. }) && e.to_string().contains("huge.prototxt"));
}

fn small() -> NetDef {
    parse(&net_with_input(
        "3",
        "4",
        "4",
        "layer { name: \"c\" type: \"Convolution\" bottom: \"data\" top: \"c\" convolution_param { num_output: 2 kernel_size: 3 } }",
    ))
    .expect("small net")
}

#[test]
fn oversized_weight_files_are_refused_without_reading_them() {
    let net = small();
    let dir = tempfile::tempdir().expect("tempdir");
    for name in ["w.caffemodel", "w.safetensors"] {
        let p = dir.path().join(name);
        let f = std::fs::File::create(&p).expect("create");
        f.set_len(MAX_WEIGHTS_BYTES + 1).expect("sparse file");
        let e = if name.ends_with("caffemodel") {
            dejavu_net::caffemodel::load_caffemodel(&p, &net)
        } else {
            Weights::load_safetensors(&p, &net)
        }
        .expect_err("huge weights accepted");
        assert!(matches!(e, NetError::TooLarge { .. }) && e.to_string().contains(name), "{e}");
    }
}

#[test]
fn a_safetensors_header_length_past_the_limit_is_refused() {
    let net = small();
    let shapes = net.blob_shapes().expect("shapes");
    let mut bytes = (MAX_SAFETENSORS_HEADER + 1).to_le_bytes().to_vec();
    bytes.extend_from_slice(b"{}");
    let e = Weights::from_safetensors(&bytes, Path::new("w.safetensors"), &net, &shapes)
        .expect_err("header length accepted");
    assert!(matches!(e, NetError::WeightsFormat { .. }), "{e}");
    assert!(e.to_string().contains("w.safetensors") && e.to_string().contains("limit"), "{e}");
    // a header length within the limit but past the end of the file: the format's own check
    let mut bytes = 1000u64.to_le_bytes().to_vec();
    bytes.extend_from_slice(b"{}");
    let e = Weights::from_safetensors(&bytes, Path::new("w.safetensors"), &net, &shapes)
        .expect_err("header length accepted");
    assert!(e.to_string().contains("w.safetensors"), "{e}");
}

#[test]
fn caffemodel_nesting_and_blob_sizes_are_bounded() {
    let net = small();
    let shapes = net.blob_shapes().expect("shapes");
    // 10 000 nested start-group tags (field 9, wire type 3): prost's recursion limit refuses
    let bytes = vec![0x4b; 10_000];
    let e = weights_from_caffemodel(&bytes, Path::new("n.caffemodel"), &net, &shapes)
        .expect_err("nested groups accepted");
    assert!(e.to_string().contains("n.caffemodel"), "{e}");
    // a blob whose declared shape is enormous but holds 3 values: a shape mismatch, no alloc
    let layer = pb::LayerParameter {
        name: Some("c".into()),
        r#type: Some("Convolution".into()),
        blobs: vec![
            pb::BlobProto {
                shape: Some(pb::BlobShape { dim: vec![i64::MAX, i64::MAX, -1, 0] }),
                data: vec![1.0, 2.0, 3.0],
                ..Default::default()
            };
            2
        ],
    };
    let bytes = pb::NetParameter { name: None, layer: vec![layer], layers: vec![] }.encode_to_vec();
    let e = weights_from_caffemodel(&bytes, Path::new("n.caffemodel"), &net, &shapes)
        .expect_err("huge blob accepted");
    assert!(matches!(e, NetError::TensorShape { .. }), "{e}");
}

#[test]
fn mean_images_with_empty_or_overflowing_shapes_are_refused() {
    let f = Path::new("mean.binaryproto");
    let blob = |dim: Vec<i64>, data: Vec<f32>| {
        pb::BlobProto { shape: Some(pb::BlobShape { dim }), data, ..Default::default() }
            .encode_to_vec()
    };
    // an empty plane (H = 0) with no values: once a division by a zero chunk size
    for dims in [vec![1, 3, 0, 4], vec![3, 4, 0], vec![1, 3, 1 << 32, 1 << 32], vec![0, 0, 0]] {
        let e = mean_from_binaryproto(&blob(dims.clone(), vec![]), f).expect_err("accepted");
        assert!(e.to_string().contains("mean.binaryproto"), "{dims:?}: {e}");
    }
    // c * h * w wrapping around to the number of values held
    let e = mean_from_binaryproto(&blob(vec![(1 << 62) + 1, 4, 1], vec![0.0; 4]), f)
        .expect_err("wrapped shape accepted");
    assert!(e.to_string().contains("does not fit"), "{e}");
    let ok = mean_from_binaryproto(&blob(vec![1, 3, 2, 2], (0..12).map(|v| v as f32).collect()), f)
        .expect("valid mean");
    assert_eq!(ok, vec![1.5, 5.5, 9.5]);
}
