//! CPU kernels and the planned backend against naive reference implementations on random
//! inputs: grouped / strided / padded convolution, LRN, Caffe ceil pooling (max and average,
//! padded and clipped windows), BatchNorm + Scale folding, concat aliasing, batches and taps.

use std::collections::BTreeMap;

use dejavu_engine::cpu::conv::ConvKernel;
use dejavu_engine::cpu::lrn::LrnKernel;
use dejavu_engine::cpu::pool::PoolKernel;
use dejavu_engine::{Backend, CpuBackend};
use dejavu_net::{
    ConvParams, InnerProductParams, Layer, LayerKind, LrnParams, Model, NetDef, PoolMethod,
    PoolParams, Preprocess, ResizeMode, RoundMode, Shape, Tensor, Weights, WeightsOrigin,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

fn rel_err(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let num: f64 = a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum();
    let den: f64 = b.iter().map(|y| f64::from(*y).powi(2)).sum();
    (num / den.max(1e-30)).sqrt()
}

fn conv_params(n: usize, k: usize, s: usize, p: usize, g: usize) -> ConvParams {
    ConvParams {
        num_output: n,
        kernel_h: k,
        kernel_w: k,
        stride_h: s,
        stride_w: s,
        pad_h: p,
        pad_w: p,
        group: g,
        bias_term: true,
    }
}

/// Direct 7-loop convolution with groups.
fn naive_conv(x: &[f32], i: Shape, p: &ConvParams, w: &[f32], b: &[f32]) -> (Vec<f32>, Shape) {
    let oh = (i.h + 2 * p.pad_h - p.kernel_h) / p.stride_h + 1;
    let ow = (i.w + 2 * p.pad_w - p.kernel_w) / p.stride_w + 1;
    let cin_g = i.c / p.group;
    let cout_g = p.num_output / p.group;
    let mut y = vec![0.0f32; p.num_output * oh * ow];
    for o in 0..p.num_output {
        let g = o / cout_g;
        for r in 0..oh {
            for c in 0..ow {
                let mut acc = f64::from(b[o]);
                for ci in 0..cin_g {
                    for ki in 0..p.kernel_h {
                        for kj in 0..p.kernel_w {
                            let ih = (r * p.stride_h + ki) as isize - p.pad_h as isize;
                            let iw = (c * p.stride_w + kj) as isize - p.pad_w as isize;
                            if ih < 0 || iw < 0 || ih >= i.h as isize || iw >= i.w as isize {
                                continue;
                            }
                            let xv = x[((g * cin_g + ci) * i.h + ih as usize) * i.w + iw as usize];
                            let wv = w[((o * cin_g + ci) * p.kernel_h + ki) * p.kernel_w + kj];
                            acc += f64::from(xv) * f64::from(wv);
                        }
                    }
                }
                y[(o * oh + r) * ow + c] = acc as f32;
            }
        }
    }
    (y, Shape::new(p.num_output, oh, ow))
}

/// Held by the convolution tests so that `conv_fallback_matches_naive`'s switch to the `gemm`
/// crate never overlaps the test of our own kernel.
static CONV_PATH: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn grouped_strided_padded_conv_matches_naive() {
    let _path = CONV_PATH.lock().unwrap_or_else(|e| e.into_inner());
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    // (input, params): AlexNet-like conv2 (group 2, pad 2), strided conv1-like, pointwise, 3x3 pad 1.
    let cases = [
        (Shape::new(8, 13, 11), conv_params(6, 5, 1, 2, 2)),
        (Shape::new(3, 31, 29), conv_params(5, 11, 4, 0, 1)),
        (Shape::new(7, 9, 9), conv_params(4, 1, 1, 0, 1)),
        (Shape::new(6, 10, 7), conv_params(6, 3, 2, 1, 3)),
        (Shape::new(4, 8, 8), conv_params(8, 3, 1, 1, 1)),
        // Large enough for several L2 tiles of output rows per band (K = 144, 70 columns a row).
        (Shape::new(16, 70, 70), conv_params(8, 3, 1, 1, 1)),
        // Strided 11x11 with padding on a wide input (phase-split im2col), and stride 2 with an
        // odd width.
        (Shape::new(3, 45, 47), conv_params(4, 11, 4, 2, 1)),
        (Shape::new(3, 23, 31), conv_params(5, 3, 2, 0, 1)),
        (Shape::new(2, 17, 19), conv_params(3, 5, 3, 4, 1)),
        // Few columns, many output channels: the channel split (several weight panels per
        // part) on a padded grid and on a pointwise input; a grid exactly 16 wide.
        (Shape::new(12, 14, 14), conv_params(40, 3, 1, 1, 1)),
        (Shape::new(12, 14, 14), conv_params(40, 1, 1, 0, 1)),
        (Shape::new(5, 9, 14), conv_params(70, 3, 1, 1, 1)),
        // SqueezeNet conv1-like (stride 2 phases, 1 garbage column per grid row) and a 13x13
        // map whose grid (15) is too narrow for it (im2col + our kernel).
        (Shape::new(3, 35, 35), conv_params(10, 3, 2, 0, 1)),
        (Shape::new(6, 13, 13), conv_params(9, 3, 1, 1, 1)),
        // K = 300 and 360: several passes over K, partial sums kept in the output.
        (Shape::new(300, 9, 11), conv_params(20, 1, 1, 0, 1)),
        (Shape::new(40, 12, 17), conv_params(12, 3, 1, 1, 1)),
    ];
    for (input, p) in cases {
        let k = input.c / p.group * p.kernel_h * p.kernel_w;
        let w = random(&mut rng, p.num_output * k);
        let b = random(&mut rng, p.num_output);
        let x = random(&mut rng, input.len());
        let (want, oshape) = naive_conv(&x, input, &p, &w, &b);
        let mut kern = ConvKernel::new(p.clone(), input, oshape, w, b);
        let mut y = vec![f32::NAN; oshape.len()];
        let mut scratch = vec![0.0; kern.scratch_len(8)];
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().expect("pool");
        // The fused activation: none, ReLU, leaky ReLU (applied to the reference here).
        for relu in [None, Some(0.0f32), Some(0.55)] {
            kern.relu = relu;
            let want: Vec<f32> = match relu {
                None => want.clone(),
                Some(s) => want.iter().map(|&v| if v > 0.0 { v } else { v * s }).collect(),
            };
            // Serial, row bands across threads, and (few rows) output channels across threads.
            for threads in [1, 2, 3, 8] {
                y.fill(f32::NAN);
                pool.install(|| kern.run(&x, &mut y, &mut scratch, threads));
                let e = rel_err(&y, &want);
                assert!(
                    e < 1e-5,
                    "conv {input} {p:?} relu {relu:?} threads {threads}: rel err {e}"
                );
            }
        }
    }
}

/// The `gemm` crate path (taken where AVX-512 is missing) against the same reference, forced
/// with `FORCE_FALLBACK` (process-wide: other tests running meanwhile may take it too, and are
/// right either way; the test of our own kernel waits on `CONV_PATH`).
#[test]
fn conv_fallback_matches_naive() {
    use dejavu_engine::cpu::matmul::FORCE_FALLBACK;
    use std::sync::atomic::Ordering;
    let _path = CONV_PATH.lock().unwrap_or_else(|e| e.into_inner());
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let cases = [
        (Shape::new(8, 13, 11), conv_params(6, 5, 1, 2, 2)),
        (Shape::new(3, 45, 47), conv_params(4, 11, 4, 2, 1)),
        (Shape::new(7, 9, 9), conv_params(4, 1, 1, 0, 1)),
        (Shape::new(12, 14, 14), conv_params(40, 3, 1, 1, 1)),
    ];
    FORCE_FALLBACK.store(true, Ordering::Relaxed);
    for (input, p) in cases {
        let k = input.c / p.group * p.kernel_h * p.kernel_w;
        let w = random(&mut rng, p.num_output * k);
        let b = random(&mut rng, p.num_output);
        let x = random(&mut rng, input.len());
        let (want, oshape) = naive_conv(&x, input, &p, &w, &b);
        let kern = ConvKernel::new(p.clone(), input, oshape, w, b);
        let mut y = vec![f32::NAN; oshape.len()];
        let mut scratch = vec![0.0; kern.scratch_len(2)];
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().expect("pool");
        for threads in [1, 2] {
            y.fill(f32::NAN);
            pool.install(|| kern.run(&x, &mut y, &mut scratch, threads));
            let e = rel_err(&y, &want);
            assert!(e < 1e-5, "fallback conv {input} {p:?} threads {threads}: rel err {e}");
        }
    }
    FORCE_FALLBACK.store(false, Ordering::Relaxed);
}

fn naive_lrn(x: &[f32], s: Shape, p: &LrnParams) -> Vec<f32> {
    let plane = s.h * s.w;
    let pre = (p.local_size - 1) / 2;
    let mut y = vec![0.0; x.len()];
    for c in 0..s.c {
        let lo = c.saturating_sub(pre);
        let hi = (c + p.local_size - pre).min(s.c); // exclusive
        for i in 0..plane {
            let sum: f64 = (lo..hi).map(|cc| f64::from(x[cc * plane + i]).powi(2)).sum();
            let d = f64::from(p.k) + f64::from(p.alpha) / p.local_size as f64 * sum;
            y[c * plane + i] = (f64::from(x[c * plane + i]) / d.powf(f64::from(p.beta))) as f32;
        }
    }
    y
}

#[test]
fn lrn_matches_naive() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for (shape, p) in [
        (Shape::new(12, 5, 7), LrnParams { local_size: 5, alpha: 1e-1, beta: 0.75, k: 1.0 }),
        (Shape::new(3, 4, 4), LrnParams { local_size: 5, alpha: 2.0, beta: 0.75, k: 2.0 }),
        (Shape::new(9, 3, 3), LrnParams { local_size: 3, alpha: 0.5, beta: 0.6, k: 1.5 }),
    ] {
        let x: Vec<f32> = random(&mut rng, shape.len()).iter().map(|v| v * 4.0).collect();
        let want = naive_lrn(&x, shape, &p);
        let k = LrnKernel { p: p.clone(), shape };
        let mut y = vec![f32::NAN; shape.len()];
        let mut scratch = vec![0.0; k.scratch_len()];
        k.run(&x, &mut y, &mut scratch);
        let e = rel_err(&y, &want);
        assert!(e < 1e-5, "lrn {shape} {p:?}: rel err {e}");
    }
}

/// Caffe's pooling, written out from its source independently of the kernel.
fn naive_pool(x: &[f32], s: Shape, p: &PoolParams) -> (Vec<f32>, Shape) {
    let dim = |i: usize, k: usize, st: usize, pad: usize| {
        let span = (i + 2 * pad - k) as f64 / st as f64;
        let mut o = match p.round {
            RoundMode::Ceil => span.ceil() as usize + 1,
            RoundMode::Floor => span.floor() as usize + 1,
        };
        if pad > 0 && (o - 1) * st >= i + pad {
            o -= 1;
        }
        o
    };
    let (oh, ow) =
        (dim(s.h, p.kernel_h, p.stride_h, p.pad_h), dim(s.w, p.kernel_w, p.stride_w, p.pad_w));
    let mut y = vec![0.0; s.c * oh * ow];
    for c in 0..s.c {
        for r in 0..oh {
            for q in 0..ow {
                let hs = (r * p.stride_h) as isize - p.pad_h as isize;
                let ws = (q * p.stride_w) as isize - p.pad_w as isize;
                let he = (hs + p.kernel_h as isize).min((s.h + p.pad_h) as isize);
                let we = (ws + p.kernel_w as isize).min((s.w + p.pad_w) as isize);
                let size = ((he - hs) * (we - ws)) as f32;
                let (hs, ws) = (hs.max(0), ws.max(0));
                let (he, we) = (he.min(s.h as isize), we.min(s.w as isize));
                let mut m = f32::NEG_INFINITY;
                let mut sum = 0.0;
                for i in hs..he {
                    for j in ws..we {
                        let v = x[(c * s.h + i as usize) * s.w + j as usize];
                        m = m.max(v);
                        sum += v;
                    }
                }
                y[(c * oh + r) * ow + q] = match p.method {
                    PoolMethod::Max => m,
                    PoolMethod::Ave => sum / size,
                };
            }
        }
    }
    (y, Shape::new(s.c, oh, ow))
}

fn pool_params(method: PoolMethod, k: usize, s: usize, p: usize, round: RoundMode) -> PoolParams {
    PoolParams {
        method,
        kernel_h: k,
        kernel_w: k,
        stride_h: s,
        stride_w: s,
        pad_h: p,
        pad_w: p,
        global: false,
        round,
    }
}

#[test]
fn ceil_pooling_matches_naive() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for method in [PoolMethod::Max, PoolMethod::Ave] {
        for (shape, k, s, p, round) in [
            (Shape::new(3, 13, 13), 3, 2, 0, RoundMode::Ceil), // SqueezeNet-style: 13 -> 6
            (Shape::new(2, 14, 14), 3, 2, 0, RoundMode::Ceil), // partial last window: 14 -> 7
            (Shape::new(2, 14, 14), 3, 2, 1, RoundMode::Ceil), // GoogLeNet-style padded
            (Shape::new(2, 10, 9), 3, 1, 1, RoundMode::Ceil),  // inception pool: same size
            (Shape::new(2, 7, 7), 5, 3, 0, RoundMode::Ceil),
            (Shape::new(2, 5, 5), 2, 3, 1, RoundMode::Ceil), // last window dropped by the pad rule
            (Shape::new(2, 112, 112), 3, 2, 0, RoundMode::Floor),
            (Shape::new(3, 113, 113), 3, 2, 0, RoundMode::Ceil), // SqueezeNet pool1: 113 -> 56
            (Shape::new(2, 9, 11), 2, 2, 0, RoundMode::Ceil),    // 2x2/2 with a clipped last window
            (Shape::new(2, 8, 8), 2, 2, 0, RoundMode::Floor),
            (Shape::new(2, 15, 17), 3, 1, 1, RoundMode::Ceil), // inception pool, odd sizes
            (Shape::new(2, 11, 6), 3, 2, 2, RoundMode::Ceil),  // pad 2: clipped left windows
            (Shape::new(2, 13, 13), 4, 3, 1, RoundMode::Ceil), // generic window
            (Shape::new(3, 14, 14), 3, 1, 1, RoundMode::Ceil), // GoogLeNet 4a-4e pools
            (Shape::new(2, 7, 5), 5, 1, 2, RoundMode::Ceil),   // same-size 5x5 on a narrow plane
            (Shape::new(2, 1, 3), 3, 1, 1, RoundMode::Ceil),   // one row
            (Shape::new(2, 4, 1), 3, 1, 1, RoundMode::Floor),  // one column
        ] {
            let x = random(&mut rng, shape.len());
            let pp = pool_params(method, k, s, p, round);
            let (want, oshape) = naive_pool(&x, shape, &pp);
            let kern = PoolKernel::new(&pp, shape).expect("fits");
            assert_eq!(kern.output, oshape, "{method:?} {shape} k{k} s{s} p{p}");
            let mut y = vec![f32::NAN; oshape.len()];
            let (ip, op) = (shape.h * shape.w, oshape.h * oshape.w);
            for (yc, xc) in y.chunks_exact_mut(op).zip(x.chunks_exact(ip)) {
                kern.run_plane(xc, yc);
            }
            let e = rel_err(&y, &want);
            assert!(e < 1e-6, "{method:?} {shape} k{k} s{s} p{p}: rel err {e}");
            // All channels in one call gives the same.
            let mut y2 = vec![f32::NAN; oshape.len()];
            kern.run_channels(&x, &mut y2);
            assert_eq!(y, y2, "{method:?} {shape} k{k} s{s} p{p}: run_channels");
            // Bands of output rows (how threads split a plane) give the same.
            if kern.splits_rows() {
                for bands in [2, 3] {
                    let rows = oshape.h.div_ceil(bands);
                    let mut y3 = vec![f32::NAN; oshape.len()];
                    for r0 in (0..oshape.h).step_by(rows.max(1)) {
                        // SAFETY: y3 holds the whole output; bands run one after another.
                        unsafe {
                            kern.run_rows(&x, y3.as_mut_ptr(), r0, (r0 + rows).min(oshape.h))
                        };
                    }
                    assert_eq!(
                        y, y3,
                        "{method:?} {shape} k{k} s{s} p{p}: run_rows in {bands} bands"
                    );
                }
            }
        }
    }
    // A rectangular window with different strides.
    for method in [PoolMethod::Max, PoolMethod::Ave] {
        let shape = Shape::new(3, 12, 17);
        let pp = PoolParams {
            kernel_h: 2,
            kernel_w: 3,
            stride_h: 1,
            stride_w: 2,
            pad_h: 1,
            pad_w: 1,
            ..pool_params(method, 3, 1, 0, RoundMode::Ceil)
        };
        let x = random(&mut rng, shape.len());
        let (want, oshape) = naive_pool(&x, shape, &pp);
        let kern = PoolKernel::new(&pp, shape).expect("fits");
        assert_eq!(kern.output, oshape);
        let mut y = vec![f32::NAN; oshape.len()];
        kern.run_channels(&x, &mut y);
        let e = rel_err(&y, &want);
        assert!(e < 1e-6, "{method:?} rectangular: rel err {e}");
    }
    // Global max pooling.
    let shape = Shape::new(5, 7, 9);
    let x = random(&mut rng, shape.len());
    let pp = PoolParams { global: true, ..pool_params(PoolMethod::Max, 1, 1, 0, RoundMode::Ceil) };
    let kern = PoolKernel::new(&pp, shape).expect("fits");
    let mut y = vec![0.0; 5];
    kern.run_channels(&x, &mut y);
    for (c, v) in y.iter().enumerate() {
        let m = x[c * 63..(c + 1) * 63].iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
        assert_eq!(*v, m);
    }
    // Global average pooling is the plain mean.
    let shape = Shape::new(4, 13, 13);
    let x = random(&mut rng, shape.len());
    let pp = PoolParams { global: true, ..pool_params(PoolMethod::Ave, 1, 1, 0, RoundMode::Ceil) };
    let kern = PoolKernel::new(&pp, shape).expect("fits");
    assert_eq!(kern.output, Shape::new(4, 1, 1));
    let mut y = [0.0; 4];
    for (yc, xc) in y.chunks_exact_mut(1).zip(x.chunks_exact(169)) {
        kern.run_plane(xc, yc);
    }
    for (c, v) in y.iter().enumerate() {
        let mean = x[c * 169..(c + 1) * 169].iter().sum::<f32>() / 169.0;
        assert!((v - mean).abs() < 1e-6);
    }
}

// ---------------------------------------------------------------------------------------------
// A small network through the planned backend vs. a layer-by-layer naive forward.

fn layer(name: &str, kind: LayerKind, bottoms: &[&str], top: &str) -> Layer {
    Layer {
        name: name.into(),
        kind,
        bottoms: bottoms.iter().map(|s| s.to_string()).collect(),
        tops: vec![top.into()],
    }
}

fn t(shape: Vec<usize>, data: Vec<f32>) -> Tensor {
    Tensor { shape, data }
}

/// conv(+BN+Scale+leaky ReLU) -> LRN -> pool -> two branches (1x1, grouped 3x3 + ReLU) ->
/// concat -> ave pool (padded) -> fc + ReLU -> dropout -> fc -> softmax.
fn small_model(seed: u64) -> Model {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let relu = |s: f32| LayerKind::ReLU { negative_slope: s };
    let layers = vec![
        layer("data", LayerKind::Input(Shape::new(3, 23, 21)), &[], "data"),
        layer("conv1", LayerKind::Convolution(conv_params(8, 3, 2, 1, 1)), &["data"], "conv1"),
        layer("bn1", LayerKind::BatchNorm { eps: 1e-5 }, &["conv1"], "conv1"),
        layer("sc1", LayerKind::Scale { bias_term: true }, &["conv1"], "conv1"),
        layer("relu1", relu(0.55), &["conv1"], "conv1"),
        layer(
            "norm1",
            LayerKind::Lrn(LrnParams { local_size: 5, alpha: 1e-2, beta: 0.75, k: 1.0 }),
            &["conv1"],
            "norm1",
        ),
        layer(
            "pool1",
            LayerKind::Pooling(pool_params(PoolMethod::Max, 3, 2, 0, RoundMode::Ceil)),
            &["norm1"],
            "pool1",
        ),
        layer("a", LayerKind::Convolution(conv_params(6, 1, 1, 0, 1)), &["pool1"], "a"),
        layer("relu_a", relu(0.0), &["a"], "a"),
        layer("b", LayerKind::Convolution(conv_params(4, 3, 1, 1, 2)), &["pool1"], "b"),
        layer("relu_b", relu(0.0), &["b"], "b"),
        layer("cat", LayerKind::Concat, &["a", "b"], "cat"),
        layer(
            "pool2",
            LayerKind::Pooling(pool_params(PoolMethod::Ave, 3, 2, 1, RoundMode::Ceil)),
            &["cat"],
            "pool2",
        ),
        layer(
            "fc1",
            LayerKind::InnerProduct(InnerProductParams { num_output: 20, bias_term: true }),
            &["pool2"],
            "fc1",
        ),
        layer("relu_fc", relu(0.0), &["fc1"], "fc1"),
        layer("drop", LayerKind::Dropout, &["fc1"], "fc1"),
        layer(
            "fc2",
            LayerKind::InnerProduct(InnerProductParams { num_output: 7, bias_term: true }),
            &["fc1"],
            "fc2",
        ),
        layer("prob", LayerKind::Softmax, &["fc2"], "prob"),
    ];
    let net = NetDef { name: "small".into(), layers };
    let shapes = net.blob_shapes().expect("shapes");
    let mut w = BTreeMap::new();
    let mut add_conv = |rng: &mut ChaCha8Rng, name: &str, cin: usize, p: ConvParams| {
        let k = cin / p.group * p.kernel_h * p.kernel_w;
        w.insert(
            name.to_string(),
            vec![
                t(
                    vec![p.num_output, cin / p.group, p.kernel_h, p.kernel_w],
                    random(rng, p.num_output * k),
                ),
                t(vec![p.num_output], random(rng, p.num_output)),
            ],
        );
    };
    add_conv(&mut rng, "conv1", 3, conv_params(8, 3, 2, 1, 1));
    add_conv(&mut rng, "a", 8, conv_params(6, 1, 1, 0, 1));
    add_conv(&mut rng, "b", 8, conv_params(4, 3, 1, 1, 2));
    let pos =
        |rng: &mut ChaCha8Rng, n| (0..n).map(|_| rng.random_range(0.5f32..2.0)).collect::<Vec<_>>();
    let mean = random(&mut rng, 8);
    let var = pos(&mut rng, 8);
    w.insert("bn1".into(), vec![t(vec![8], mean), t(vec![8], var), t(vec![1], vec![2.0])]);
    let gamma = pos(&mut rng, 8);
    let beta = random(&mut rng, 8);
    w.insert("sc1".into(), vec![t(vec![8], gamma), t(vec![8], beta)]);
    let fc_in = shapes.blob("pool2").expect("pool2").len();
    w.insert(
        "fc1".into(),
        vec![t(vec![20, fc_in], random(&mut rng, 20 * fc_in)), t(vec![20], random(&mut rng, 20))],
    );
    w.insert(
        "fc2".into(),
        vec![t(vec![7, 20], random(&mut rng, 140)), t(vec![7], random(&mut rng, 7))],
    );
    Model {
        name: "small".into(),
        net,
        weights: Weights { layers: w },
        weights_origin: WeightsOrigin::SeededRandom(seed),
        preprocess: Preprocess {
            input_w: 21,
            input_h: 23,
            mean_bgr: [0.0; 3],
            scale: 1.0,
            resize: ResizeMode::Whole,
        },
        labels: None,
        source: "test".into(),
    }
}

/// Layer-by-layer reference forward of one image; returns every blob's final value.
fn naive_forward(m: &Model, x: &[f32]) -> BTreeMap<String, Vec<f32>> {
    let shapes = m.net.blob_shapes().expect("shapes");
    let mut blobs: BTreeMap<String, Vec<f32>> = BTreeMap::new();
    for (li, l) in m.net.layers.iter().enumerate() {
        let ins = &shapes.layer_inputs[li];
        let w = m.weights.layer(&l.name);
        let bottom = l.bottoms.first().map(|b| blobs[b].clone());
        let out = match &l.kind {
            LayerKind::Input(_) => x.to_vec(),
            LayerKind::Convolution(p) => {
                let w = w.expect("w");
                naive_conv(&bottom.expect("b"), ins[0], p, &w[0].data, &w[1].data).0
            }
            LayerKind::BatchNorm { eps } => {
                let w = w.expect("w");
                let sf = 1.0 / w[2].data[0];
                let plane = ins[0].h * ins[0].w;
                let mut v = bottom.expect("b");
                for (i, x) in v.iter_mut().enumerate() {
                    let c = i / plane;
                    *x = (*x - w[0].data[c] * sf) / (w[1].data[c] * sf + eps).sqrt();
                }
                v
            }
            LayerKind::Scale { .. } => {
                let w = w.expect("w");
                let plane = ins[0].h * ins[0].w;
                let mut v = bottom.expect("b");
                for (i, x) in v.iter_mut().enumerate() {
                    let c = i / plane;
                    *x = *x * w[0].data[c] + w[1].data[c];
                }
                v
            }
            LayerKind::ReLU { negative_slope } => bottom
                .expect("b")
                .iter()
                .map(|&v| if v > 0.0 { v } else { v * negative_slope })
                .collect(),
            LayerKind::Lrn(p) => naive_lrn(&bottom.expect("b"), ins[0], p),
            LayerKind::Pooling(p) => naive_pool(&bottom.expect("b"), ins[0], p).0,
            LayerKind::Concat => l.bottoms.iter().flat_map(|b| blobs[b].clone()).collect(),
            LayerKind::InnerProduct(p) => {
                let w = w.expect("w");
                let xin = bottom.expect("b");
                (0..p.num_output)
                    .map(|o| {
                        let row = &w[0].data[o * xin.len()..(o + 1) * xin.len()];
                        row.iter().zip(&xin).map(|(a, b)| f64::from(a * b)).sum::<f64>() as f32
                            + w[1].data[o]
                    })
                    .collect()
            }
            LayerKind::Dropout => bottom.expect("b"),
            LayerKind::Softmax => {
                let v = bottom.expect("b");
                let mx = v.iter().cloned().fold(f32::MIN, f32::max);
                let e: Vec<f32> = v.iter().map(|x| (x - mx).exp()).collect();
                let s: f32 = e.iter().sum();
                e.iter().map(|x| x / s).collect()
            }
        };
        blobs.insert(l.tops[0].clone(), out);
    }
    blobs
}

#[test]
fn planned_backend_matches_naive_forward() {
    let m = small_model(7);
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let x = random(&mut rng, 3 * 23 * 21);
    let want = naive_forward(&m, &x);
    for threads in [1, 2] {
        let mut be = CpuBackend::new(&m, threads).expect("plan");
        // BN + Scale + leaky ReLU fold into conv1, ReLUs into a, b and fc1, dropout vanishes.
        assert_eq!(be.step_count(), 10, "fused plan");
        // Blobs whose lifetimes do not overlap share buffers; every tap still comes out right
        // (each is copied out when complete, before its buffer is reused).
        assert!(be.buffer_count() < 8, "{} buffers for 10 steps", be.buffer_count());
        let taps =
            ["conv1", "norm1", "pool1", "a", "b", "cat", "pool2", "fc1", "drop", "fc2", "prob"];
        let got = be.forward(&x, 1, &taps).expect("forward");
        for (name, g) in taps.iter().zip(&got) {
            let blob = if *name == "drop" { "fc1" } else { name };
            let e = rel_err(g, &want[blob]);
            assert!(e < 1e-5, "threads {threads}: blob {name}: rel err {e}");
        }
    }
}

#[test]
fn batch_equals_singles_and_taps_stop_early() {
    let m = small_model(11);
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let n = 5;
    let len = 3 * 23 * 21;
    let x = random(&mut rng, n * len);
    let mut be = CpuBackend::new(&m, 2).expect("plan");
    let taps = ["pool1", "cat", "prob"];
    let batch = be.forward(&x, n, &taps).expect("batch");
    for i in 0..n {
        let single = be.forward(&x[i * len..(i + 1) * len], 1, &taps).expect("single");
        for (k, (b, s)) in batch.iter().zip(&single).enumerate() {
            let d = b.len() / n;
            // Convolutions give the same bits; inner products at batch 1 run as a matrix-vector
            // product whose sums are ordered differently from the batched GEMM's.
            let e = rel_err(&b[i * d..(i + 1) * d], s);
            assert!(e < 1e-5, "image {i} tap {}: rel err {e}", taps[k]);
            if taps[k] != "prob" {
                assert_eq!(&b[i * d..(i + 1) * d], s.as_slice(), "image {i} tap {}", taps[k]);
            }
        }
    }
    // pool1 needs the first steps only; prob needs all of them.
    let all = be.steps_for(&["prob"]).expect("prob");
    let early = be.steps_for(&["pool1"]).expect("pool1");
    assert_eq!(all, be.step_count());
    assert!(early < all && early > 0, "pool1 runs {early} of {all} steps");
    assert!(be.flops_per_image(&["pool1"]).expect("f") < be.flops_per_image(&["prob"]).expect("f"));
    assert_eq!(
        be.flops_per_image(&["prob"]).expect("f"),
        dejavu_engine::flops(&m, &["prob"]).expect("f")
    );
    let p1 = be.forward(&x[len..2 * len], 1, &["pool1"]).expect("pool1");
    assert_eq!(p1[0].len(), m.net.blob_shapes().expect("s").blob("pool1").expect("p").len());
    // The unknown-tap error lists the valid names; a tap inside a fused step is refused.
    let e = be.forward(&x[..len], 1, &["nope"]).expect_err("unknown").to_string();
    assert!(e.contains("nope") && e.contains("pool1") && e.contains("prob"), "{e}");
    assert!(be.forward(&x[..len], 1, &["bn1"]).is_err());
    let e = be.forward(&x[..len - 1], 1, &["prob"]).expect_err("short input").to_string();
    assert!(e.contains("expected"), "{e}");
}

#[test]
fn gemv_matches_naive_on_odd_sizes() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for (n, k) in [(1, 1), (3, 17), (4, 16), (7, 33), (13, 100), (64, 9216)] {
        let w = random(&mut rng, n * k);
        let x = random(&mut rng, k);
        let want: Vec<f32> = (0..n)
            .map(|j| (0..k).map(|i| f64::from(w[j * k + i]) * f64::from(x[i])).sum::<f64>() as f32)
            .collect();
        let mut y = vec![f32::NAN; n];
        dejavu_engine::cpu::ops::gemv(&w, k, &x, &mut y);
        let e = rel_err(&y, &want);
        assert!(e < 1e-5, "gemv {n}x{k}: rel err {e}");
    }
}

/// The spinning helper pool runs every part of every region exactly once, from the activating
/// thread, and passes a part's panic on to the caller.
#[test]
fn spin_pool_runs_every_part_once() {
    use dejavu_engine::cpu::spin::{SpinPool, for_chunks, for_parts};
    use std::sync::atomic::{AtomicUsize, Ordering};
    for threads in [1, 2, 3] {
        let pool = SpinPool::new(threads).expect("helpers");
        let active = pool.activate();
        for parts in [0, 1, 2, 3, 7, 64] {
            for _ in 0..200 {
                let hits: Vec<AtomicUsize> = (0..parts).map(|_| AtomicUsize::new(0)).collect();
                for_parts(parts, |p| {
                    hits[p].fetch_add(1, Ordering::Relaxed);
                });
                assert!(
                    hits.iter().all(|h| h.load(Ordering::Relaxed) == 1),
                    "threads {threads} parts {parts}"
                );
            }
        }
        let mut v = vec![0.0f32; 1000];
        for_chunks(&mut v, 64, |i, c| {
            c.iter_mut().enumerate().for_each(|(j, x)| *x = (i * 64 + j) as f32)
        });
        assert!(v.iter().enumerate().all(|(i, &x)| x == i as f32), "threads {threads}: chunks");
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            for_parts(4, |p| assert!(p != 2, "part 2 fails"))
        }));
        assert!(r.is_err(), "threads {threads}: a failing part must fail the region");
        drop(active);
    }
}
