//! The wgpu backend against the CPU backend of `dejavu-engine` on small networks built in code
//! with random weights and inputs, one per layer type (relative L2 error <= 1e-4), plus the
//! split paths (weights chunked by output rows, batches split into sub-batches) forced with a
//! small binding limit. Runs on a software adapter (Mesa lavapipe in CI); skips, saying why,
//! only when no software adapter exists at all.

use dejavu_engine::{Backend, CpuBackend};
mod common;
use common::{choice, have_adapter, missing, rel_err};
use dejavu_engine_wgpu::WgpuBackend;
use dejavu_net::{
    ConvParams, InnerProductParams, Layer, LayerKind, LrnParams, Model, NetDef, PoolMethod,
    PoolParams, Preprocess, ResizeMode, RoundMode, Shape, Tensor, Weights, WeightsOrigin,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn layer(name: &str, kind: LayerKind, bottoms: &[&str], top: &str) -> Layer {
    Layer {
        name: name.into(),
        kind,
        bottoms: bottoms.iter().map(|s| s.to_string()).collect(),
        tops: vec![top.into()],
    }
}

fn conv(n: usize, k: usize, s: usize, p: usize, g: usize, bias: bool) -> LayerKind {
    LayerKind::Convolution(ConvParams {
        num_output: n,
        kernel_h: k,
        kernel_w: k,
        stride_h: s,
        stride_w: s,
        pad_h: p,
        pad_w: p,
        group: g,
        bias_term: bias,
    })
}

fn pool(
    method: PoolMethod,
    k: usize,
    s: usize,
    p: usize,
    round: RoundMode,
    global: bool,
) -> LayerKind {
    LayerKind::Pooling(PoolParams {
        method,
        kernel_h: k,
        kernel_w: k,
        stride_h: s,
        stride_w: s,
        pad_h: p,
        pad_w: p,
        global,
        round,
    })
}

fn relu(slope: f32) -> LayerKind {
    LayerKind::ReLU { negative_slope: slope }
}

/// A model over `layers` with random weights of the right shapes for every parametrised layer.
fn model(name: &str, layers: Vec<Layer>, seed: u64) -> Model {
    let net = NetDef { name: name.into(), layers };
    let shapes = net.blob_shapes().expect("test net is valid");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut rand = |n: usize, lo: f32, hi: f32| -> Vec<f32> {
        (0..n).map(|_| rng.random_range(lo..hi)).collect()
    };
    let mut weights = Weights::default();
    for (i, l) in net.layers.iter().enumerate() {
        let input = shapes.layer_inputs[i].first().copied();
        let t = |shape: Vec<usize>, data: Vec<f32>| Tensor { shape, data };
        let blobs = match &l.kind {
            LayerKind::Convolution(p) => {
                let i = input.expect("conv input");
                let k = i.c / p.group * p.kernel_h * p.kernel_w;
                let scale = (1.0 / k as f32).sqrt();
                let mut v = vec![t(
                    vec![p.num_output, i.c / p.group, p.kernel_h, p.kernel_w],
                    rand(p.num_output * k, -scale, scale),
                )];
                if p.bias_term {
                    v.push(t(vec![p.num_output], rand(p.num_output, -0.5, 0.5)));
                }
                v
            }
            LayerKind::InnerProduct(p) => {
                let k = input.expect("ip input").len();
                let scale = (1.0 / k as f32).sqrt();
                let mut v = vec![t(vec![p.num_output, k], rand(p.num_output * k, -scale, scale))];
                if p.bias_term {
                    v.push(t(vec![p.num_output], rand(p.num_output, -0.5, 0.5)));
                }
                v
            }
            LayerKind::BatchNorm { .. } => {
                let c = input.expect("bn input").c;
                vec![
                    t(vec![c], rand(c, -0.5, 0.5)),
                    t(vec![c], rand(c, 0.5, 2.0)),
                    t(vec![1], vec![0.8]),
                ]
            }
            LayerKind::Scale { bias_term } => {
                let c = input.expect("scale input").c;
                let mut v = vec![t(vec![c], rand(c, 0.5, 1.5))];
                if *bias_term {
                    v.push(t(vec![c], rand(c, -0.5, 0.5)));
                }
                v
            }
            _ => continue,
        };
        weights.layers.insert(l.name.clone(), blobs);
    }
    let (w, h) = shapes.input().map(|(_, s)| (s.w, s.h)).unwrap_or((1, 1));
    Model {
        name: name.into(),
        net,
        weights,
        weights_origin: WeightsOrigin::SeededRandom(seed),
        preprocess: Preprocess {
            input_w: w,
            input_h: h,
            mean_bgr: [0.0; 3],
            scale: 1.0,
            resize: ResizeMode::Whole,
        },
        labels: None,
        source: "test".into(),
    }
}

fn input_len(m: &Model) -> usize {
    m.net.blob_shapes().expect("valid").input().map(|(_, s)| s.len()).unwrap_or(0)
}

/// Runs `taps` on both backends at `batch` and checks every tap to 1e-4 relative L2.
fn check(m: &Model, taps: &[&str], batch: usize, gpu: &mut WgpuBackend) {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let x: Vec<f32> = (0..batch * input_len(m)).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let mut cpu = CpuBackend::new(m, 1).expect("cpu backend");
    let want = cpu.forward(&x, batch, taps).expect("cpu forward");
    let got = gpu.forward(&x, batch, taps).expect("gpu forward");
    assert_eq!(got.len(), taps.len());
    for ((t, g), w) in taps.iter().zip(&got).zip(&want) {
        let e = rel_err(g, w);
        eprintln!("{}: tap {t} batch {batch}: {} values, rel L2 {e:.2e}", m.name, g.len());
        assert!(e <= 1e-4, "{}: tap {t} batch {batch}: relative L2 error {e:.3e} > 1e-4", m.name);
    }
}

fn run(m: &Model, taps: &[&str], batches: &[usize]) {
    let mut gpu = WgpuBackend::new(m, choice()).expect("wgpu backend on the software adapter");
    for &b in batches {
        check(m, taps, b, &mut gpu);
    }
}

fn input(c: usize, h: usize, w: usize) -> Layer {
    layer("data", LayerKind::Input(Shape::new(c, h, w)), &[], "data")
}

#[test]
fn convolutions_plain_strided_grouped_fused_relu() {
    if !have_adapter() {
        return;
    }
    let m = model(
        "conv",
        vec![
            input(3, 23, 21),
            layer("conv1", conv(16, 11, 4, 1, 1, true), &["data"], "conv1"),
            layer("relu1", relu(0.0), &["conv1"], "conv1"),
            layer("conv2", conv(70, 5, 1, 2, 2, false), &["conv1"], "conv2"),
            layer("relu2", relu(0.1), &["conv2"], "conv2"),
            layer("conv3", conv(9, 3, 2, 1, 1, true), &["conv2"], "conv3"),
            layer("conv4", conv(130, 1, 1, 0, 1, true), &["conv3"], "conv4"),
        ],
        1,
    );
    run(&m, &["conv1", "conv2", "conv3", "conv4"], &[1, 3]);
}

#[test]
fn lrn_and_pooling_ceil_floor_padded_global() {
    if !have_adapter() {
        return;
    }
    let m = model(
        "pool",
        vec![
            input(6, 14, 13),
            layer(
                "norm1",
                LayerKind::Lrn(LrnParams { local_size: 5, alpha: 1e-1, beta: 0.75, k: 1.0 }),
                &["data"],
                "norm1",
            ),
            layer(
                "norm2",
                LayerKind::Lrn(LrnParams { local_size: 3, alpha: 0.3, beta: 0.6, k: 2.0 }),
                &["data"],
                "norm2",
            ),
            layer(
                "pmax",
                pool(PoolMethod::Max, 3, 2, 0, RoundMode::Ceil, false),
                &["norm1"],
                "pmax",
            ),
            layer(
                "pave",
                pool(PoolMethod::Ave, 3, 2, 1, RoundMode::Ceil, false),
                &["data"],
                "pave",
            ),
            layer(
                "pmaxpad",
                pool(PoolMethod::Max, 2, 3, 1, RoundMode::Ceil, false),
                &["data"],
                "pmaxpad",
            ),
            layer(
                "pfloor",
                pool(PoolMethod::Max, 3, 2, 0, RoundMode::Floor, false),
                &["data"],
                "pfloor",
            ),
            layer(
                "pglob",
                pool(PoolMethod::Ave, 1, 1, 0, RoundMode::Ceil, true),
                &["norm2"],
                "pglob",
            ),
        ],
        2,
    );
    run(&m, &["norm1", "norm2", "pmax", "pave", "pmaxpad", "pfloor", "pglob"], &[1, 2]);
}

#[test]
fn concat_in_place_and_copied_bottoms() {
    if !have_adapter() {
        return;
    }
    // Two convolutions and a pooling written straight into the concat output; the input blob
    // and a ReLU'd blob copied in; a second concat reusing one branch.
    let m = model(
        "concat",
        vec![
            input(4, 9, 9),
            layer("sq", conv(5, 1, 1, 0, 1, true), &["data"], "sq"),
            layer("sq_relu", relu(0.0), &["sq"], "sq"),
            layer("e1", conv(6, 1, 1, 0, 1, true), &["sq"], "e1"),
            layer("e1_relu", relu(0.0), &["e1"], "e1"),
            layer("e3", conv(7, 3, 1, 1, 1, true), &["sq"], "e3"),
            layer("e3_relu", relu(0.0), &["e3"], "e3"),
            layer("p", pool(PoolMethod::Max, 3, 1, 1, RoundMode::Ceil, false), &["data"], "p"),
            layer("cat", LayerKind::Concat, &["e1", "e3", "p", "data"], "cat"),
            layer("cat2", LayerKind::Concat, &["e3", "sq"], "cat2"),
            layer("after", conv(3, 3, 1, 0, 1, true), &["cat"], "after"),
        ],
        3,
    );
    run(&m, &["cat", "cat2", "after", "e3"], &[1, 2]);
}

#[test]
fn inner_product_softmax_dropout() {
    if !have_adapter() {
        return;
    }
    let m = model(
        "fc",
        vec![
            input(8, 5, 4),
            layer(
                "fc1",
                LayerKind::InnerProduct(InnerProductParams { num_output: 150, bias_term: true }),
                &["data"],
                "fc1",
            ),
            layer("relu1", relu(0.0), &["fc1"], "fc1"),
            layer("drop1", LayerKind::Dropout, &["fc1"], "fc1"),
            layer(
                "fc2",
                LayerKind::InnerProduct(InnerProductParams { num_output: 37, bias_term: false }),
                &["fc1"],
                "fc2",
            ),
            layer("prob", LayerKind::Softmax, &["fc2"], "prob"),
        ],
        4,
    );
    // Batches up to 8 take the matrix-vector kernel, larger ones the GEMM tile.
    run(&m, &["fc1", "fc2", "prob"], &[1, 5, 8, 9]);
}

#[test]
fn batchnorm_scale_leaky_relu_fused_and_standalone() {
    if !have_adapter() {
        return;
    }
    let m = model(
        "bn",
        vec![
            input(3, 12, 12),
            layer("conv1", conv(8, 3, 2, 1, 1, true), &["data"], "conv1"),
            layer("bn1", LayerKind::BatchNorm { eps: 1e-5 }, &["conv1"], "conv1"),
            layer("sc1", LayerKind::Scale { bias_term: true }, &["conv1"], "conv1"),
            layer("relu1", relu(0.55), &["conv1"], "conv1"),
            layer(
                "pool1",
                pool(PoolMethod::Max, 2, 2, 0, RoundMode::Floor, false),
                &["conv1"],
                "pool1",
            ),
            layer("bn2", LayerKind::BatchNorm { eps: 1e-3 }, &["pool1"], "pool1"),
            layer("sc2", LayerKind::Scale { bias_term: false }, &["pool1"], "pool1"),
            layer("relu2", relu(0.0), &["pool1"], "relu2out"),
        ],
        5,
    );
    run(&m, &["conv1", "pool1", "relu2out"], &[1, 2]);
}

#[test]
fn split_weights_and_sub_batches_under_a_small_binding_limit() {
    if !have_adapter() {
        return;
    }
    // fc1 weights: 300 x 240 floats = 288 kB, over a 64 kB limit: split into row chunks. The
    // conv1 activation (16 x 30 x 30 floats = 57.6 kB per image) forces one image per sub-batch.
    let m = model(
        "split",
        vec![
            input(3, 30, 30),
            layer("conv1", conv(16, 3, 1, 1, 1, true), &["data"], "conv1"),
            layer(
                "pool1",
                pool(PoolMethod::Max, 2, 2, 0, RoundMode::Ceil, false),
                &["conv1"],
                "pool1",
            ),
            layer("conv2", conv(15, 3, 2, 0, 1, true), &["pool1"], "conv2"),
            layer(
                "fc1",
                LayerKind::InnerProduct(InnerProductParams { num_output: 300, bias_term: true }),
                &["conv2"],
                "fc1",
            ),
        ],
        6,
    );
    let mut gpu = WgpuBackend::with_binding_limit(&m, choice(), 64 * 1024).expect("wgpu backend");
    check(&m, &["fc1", "pool1"], 3, &mut gpu);
    let t = gpu.last_timings().expect("timings recorded");
    assert_eq!(t.sub_batches, 3, "one image per sub-batch under a 64 kB binding limit");
    assert_eq!(t.batch, 3);
}

#[test]
fn forward_stops_at_the_deepest_tap_and_rejects_bad_input() {
    if !have_adapter() {
        return;
    }
    let m = model(
        "stop",
        vec![
            input(2, 6, 6),
            layer("conv1", conv(4, 3, 1, 1, 1, true), &["data"], "conv1"),
            layer("conv2", conv(4, 3, 1, 1, 1, true), &["conv1"], "conv2"),
        ],
        8,
    );
    let mut gpu = WgpuBackend::new(&m, choice()).expect("wgpu backend");
    gpu.forward(&vec![0.5; input_len(&m)], 1, &["conv1"]).expect("forward");
    let t = gpu.last_timings().expect("timings").clone();
    if gpu.has_timestamps() {
        let names: Vec<&str> = t.layers.iter().map(|(l, _)| l.as_str()).collect();
        assert_eq!(names, ["conv1"], "only layers up to the deepest tap run");
        assert!(t.device.is_some());
    }
    assert!(gpu.forward(&[0.0; 3], 1, &["conv1"]).is_err(), "wrong input size must fail");
    let mut nan = vec![0.0; input_len(&m)];
    nan[5] = f32::NAN;
    assert!(gpu.forward(&nan, 1, &["conv1"]).is_err(), "NaN input must fail");
    let err = gpu.forward(&vec![0.0; input_len(&m)], 1, &["nope"]).expect_err("unknown tap");
    assert!(err.to_string().contains("nope"), "{err}");
}

#[test]
fn alexnet_fc6_weights_split_across_storage_bindings() {
    // AlexNet's fc6 weights (4096 x 9216 floats, 151 MB) exceed lavapipe's 128 MiB binding.
    let proto = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/models/prototxt/bvlc_alexnet.prototxt");
    let proto = std::env::var_os("DEJAVU_SHARED")
        .map(|s| std::path::PathBuf::from(s).join("models/prototxt/bvlc_alexnet.prototxt"))
        .unwrap_or(proto);
    if !proto.is_file() {
        missing(&format!("{} not found (../shared beside the repository)", proto.display()));
        return;
    }
    if !have_adapter() {
        return;
    }
    let net = dejavu_net::prototxt::load_prototxt(&proto).expect("alexnet prototxt");
    let m = model("alexnet", net.layers, 9);
    let mut gpu = WgpuBackend::new(&m, choice()).expect("wgpu backend");
    let limit = gpu.limits().max_storage_buffer_binding_size.min(gpu.limits().max_buffer_size);
    let chunks = gpu.weight_bindings("fc6").expect("fc6 uploaded");
    eprintln!("binding limit {limit} bytes: fc6 weights in {chunks} buffer(s)");
    if limit < 4096 * 9216 * 4 {
        assert!(chunks > 1, "fc6 must be split under a {limit}-byte binding limit");
    }
    check(&m, &["pool5", "fc6", "fc7"], 1, &mut gpu);
}

#[test]
fn gpu_without_hardware_fails_clearly_and_auto_falls_back_to_cpu() {
    use dejavu_engine::BackendKind;
    use dejavu_engine_wgpu::{hardware_available, list_adapters, open_backend};
    let m = model(
        "tiny",
        vec![input(1, 4, 4), layer("c", conv(2, 3, 1, 1, 1, true), &["data"], "c")],
        10,
    );
    eprintln!("adapters: {:?}", list_adapters());
    if hardware_available() {
        let b = open_backend(BackendKind::Auto, &m, 1).expect("auto opens the GPU");
        assert!(b.name().starts_with("wgpu"), "auto picks the hardware GPU: {}", b.name());
        return;
    }
    let err = open_backend(BackendKind::Gpu, &m, 1)
        .err()
        .expect("no hardware GPU: --backend gpu must fail");
    let msg = err.to_string();
    eprintln!("gpu: {msg}");
    assert!(msg.contains("no hardware GPU") && msg.contains("adapters seen"), "{msg}");
    let b = open_backend(BackendKind::Auto, &m, 1).expect("auto falls back");
    assert!(
        b.name().starts_with("cpu"),
        "auto without a hardware GPU is the CPU backend, not {}",
        b.name()
    );
}
