//! Single-threaded `gemm` throughput on conv-shaped problems (profiling aid):
//! `cargo run --release -p dejavu-engine --example gemm_peak -- [M N K]...` (row-major C = A B,
//! the layout the convolutions use; best of 20 runs). `CONV=1`: SqueezeNet's convolutions, one
//! thread (`THREADS=2`: two), our AVX-512 kernel against the `gemm` crate (`CONV=conv1`: that layer
//! only).

use std::time::Instant;

fn main() {
    if std::env::var_os("GEMV").is_some() {
        return gemv_ab();
    }
    if std::env::var_os("POOL").is_some() {
        return pool_timing();
    }
    if std::env::var_os("CONV").is_some() {
        return conv_timing();
    }
    let args: Vec<usize> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let shapes: Vec<[usize; 3]> = if args.len() >= 3 {
        args.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    } else {
        vec![
            [1024, 1024, 1024],
            [64, 3136, 144],
            [256, 169, 576],
            [1000, 169, 512],
            [64, 12769, 27],
            [64, 3136, 16],
        ]
    };
    for [m, n, k] in shapes {
        let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut c = vec![0.0f32; m * n];
        let mut best = f64::MAX;
        for _ in 0..20 {
            let t = Instant::now();
            // SAFETY: the three buffers have exactly these row-major sizes.
            unsafe {
                dejavu_engine::cpu::conv::matmul_raw(
                    m,
                    n,
                    k,
                    a.as_ptr(),
                    k,
                    b.as_ptr(),
                    n,
                    c.as_mut_ptr(),
                    n,
                )
            };
            best = best.min(t.elapsed().as_secs_f64());
        }
        let mut best_cm = f64::MAX;
        for _ in 0..20 {
            let t = Instant::now();
            // SAFETY: as above, all three read column-major (C m x n, A m x k, B k x n).
            unsafe {
                gemm::gemm(
                    m,
                    n,
                    k,
                    c.as_mut_ptr(),
                    m as isize,
                    1,
                    false,
                    a.as_ptr(),
                    m as isize,
                    1,
                    b.as_ptr(),
                    k as isize,
                    1,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                )
            };
            best_cm = best_cm.min(t.elapsed().as_secs_f64());
        }
        // Our operands (W row-major m x k, col k x n with pixels contiguous) into a
        // pixel-major output (n x m, channels contiguous).
        let mut best_t = f64::MAX;
        for _ in 0..20 {
            let t = Instant::now();
            // SAFETY: dst n x m row-major, lhs = col^T (n x k, rs 1, cs n), rhs = W^T (k x m, rs 1, cs k).
            unsafe {
                gemm::gemm(
                    n,
                    m,
                    k,
                    c.as_mut_ptr(),
                    1,
                    m as isize,
                    false,
                    b.as_ptr(),
                    n as isize,
                    1,
                    a.as_ptr(),
                    1,
                    k as isize,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                )
            };
            best_t = best_t.min(t.elapsed().as_secs_f64());
        }
        let gf = |t: f64| 2.0 * (m * n * k) as f64 / t / 1e9;
        if dejavu_engine::cpu::matmul::available() {
            use dejavu_engine::cpu::matmul;
            let ap = matmul::pack(&a, m, k, k);
            let bias = vec![0.0f32; m];
            let mut best_o = f64::MAX;
            for _ in 0..20 {
                let t = Instant::now();
                // SAFETY: packed A, B k x n, C m x n, as the sizes above.
                unsafe {
                    matmul::matmul_bias_act(
                        m,
                        n,
                        k,
                        ap.as_ptr(),
                        b.as_ptr(),
                        n,
                        c.as_mut_ptr(),
                        n,
                        &bias,
                        Some(0.0),
                    )
                };
                best_o = best_o.min(t.elapsed().as_secs_f64());
            }
            println!("    our packed-weights kernel:   {:6.1} GFLOP/s", gf(best_o));
        }
        println!("    ours into pixel-major output: {:6.1} GFLOP/s", gf(best_t));
        println!(
            "M {m:5} N {n:6} K {k:5}: row-major {:8.3} ms {:6.1} GFLOP/s, column-major {:6.1} GFLOP/s",
            best * 1e3,
            gf(best),
            gf(best_cm)
        );
    }
}

/// Batch-1 inner product (fc6 shape, 4096 x 9216): our `gemv` against `gemm` with m = 1.
fn gemv_ab() {
    let (n, k) = (4096, 9216);
    let w: Vec<f32> = (0..n * k).map(|i| (i % 13) as f32 * 0.01).collect();
    let x: Vec<f32> = (0..k).map(|i| (i % 3) as f32).collect();
    let mut y = vec![0.0f32; n];
    for round in 0..3 {
        let t = Instant::now();
        dejavu_engine::cpu::ops::gemv(&w, k, &x, &mut y);
        let a = t.elapsed().as_secs_f64();
        let t = Instant::now();
        // SAFETY: y is 1 x n, x is 1 x k, w read as k x n with column stride k.
        unsafe {
            gemm::gemm(
                1,
                n,
                k,
                y.as_mut_ptr(),
                1,
                n as isize,
                false,
                x.as_ptr(),
                1,
                k as isize,
                w.as_ptr(),
                k as isize,
                1,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            )
        };
        let b = t.elapsed().as_secs_f64();
        let gb = |t: f64| (n * k * 4) as f64 / t / 1e9;
        println!(
            "round {round}: gemv {:.2} ms ({:.1} GB/s), gemm m=1 {:.2} ms ({:.1} GB/s)",
            a * 1e3,
            gb(a),
            b * 1e3,
            gb(b)
        );
    }
}

/// Max pooling 3x3/2 (ceil) on SqueezeNet's and GoogLeNet's shapes, one thread, best of 50.
fn pool_timing() {
    use dejavu_net::{PoolMethod, PoolParams, RoundMode, Shape};
    for (c, h, k, st, pad) in [
        (64, 113, 3, 2, 0),
        (128, 56, 3, 2, 0),
        (256, 27, 3, 2, 0),
        (192, 56, 3, 2, 0),
        (480, 14, 3, 1, 1),
        (832, 7, 3, 1, 1),
    ] {
        let shape = Shape::new(c, h, h);
        let pp = PoolParams {
            method: PoolMethod::Max,
            kernel_h: k,
            kernel_w: k,
            stride_h: st,
            stride_w: st,
            pad_h: pad,
            pad_w: pad,
            global: false,
            round: RoundMode::Ceil,
        };
        let Ok(kern) = dejavu_engine::cpu::pool::PoolKernel::new(&pp, shape) else { continue };
        let x: Vec<f32> = (0..shape.len()).map(|i| (i % 17) as f32).collect();
        let mut y = vec![0.0f32; kern.output.len()];
        let mut best = f64::MAX;
        for _ in 0..50 {
            let t = Instant::now();
            kern.run_channels(&x, &mut y);
            best = best.min(t.elapsed().as_secs_f64());
        }
        println!(
            "pool {c}x{h}x{h} k{k} s{st} p{pad}: {:.3} ms ({:.2} ns per input value)",
            best * 1e3,
            best * 1e9 / shape.len() as f64
        );
    }
}

/// SqueezeNet v1.1's convolution shapes through `ConvKernel::run` on one thread, best of 50:
/// our kernel, then the `gemm` crate (`FORCE_FALLBACK`).
fn conv_timing() {
    use dejavu_engine::cpu::conv::ConvKernel;
    use dejavu_engine::cpu::matmul::FORCE_FALLBACK;
    use dejavu_net::{ConvParams, Shape};
    use std::sync::atomic::Ordering;
    let cp = |n, k, s, p| ConvParams {
        num_output: n,
        kernel_h: k,
        kernel_w: k,
        stride_h: s,
        stride_w: s,
        pad_h: p,
        pad_w: p,
        group: 1,
        bias_term: true,
    };
    for (name, c, h, p) in [
        ("conv1", 3, 227, cp(64, 3, 2, 0)),
        ("fire2/squeeze", 64, 56, cp(16, 1, 1, 0)),
        ("fire2/expand1x1", 16, 56, cp(64, 1, 1, 0)),
        ("fire2/expand3x3", 16, 56, cp(64, 3, 1, 1)),
        ("fire3/squeeze", 128, 56, cp(16, 1, 1, 0)),
        ("fire4/squeeze", 128, 28, cp(32, 1, 1, 0)),
        ("fire4/expand1x1", 32, 28, cp(128, 1, 1, 0)),
        ("fire4/expand3x3", 32, 28, cp(128, 3, 1, 1)),
        ("fire5/squeeze", 256, 28, cp(32, 1, 1, 0)),
    ] {
        // CONV=NAME: that layer only (for a profiler).
        if let Some(only) = std::env::var("CONV").ok().filter(|v| v != "1")
            && only != name
        {
            continue;
        }
        let input = Shape::new(c, h, h);
        let oh = (h + 2 * p.pad_h - p.kernel_h) / p.stride_h + 1;
        let output = Shape::new(p.num_output, oh, oh);
        let k = c * p.kernel_h * p.kernel_w;
        let w: Vec<f32> = (0..p.num_output * k).map(|i| (i % 7) as f32 * 0.1 - 0.3).collect();
        let mut kern = ConvKernel::new(p.clone(), input, output, w, vec![0.1; p.num_output]);
        kern.relu = Some(0.0);
        let x: Vec<f32> = (0..input.len()).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut y = vec![0.0f32; output.len()];
        let threads: usize =
            std::env::var("THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(1);
        let pool =
            rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("thread pool");
        let mut scratch = vec![0.0f32; kern.scratch_len(threads)];
        let mut line = format!("{name:16} {:5.1} MFLOP:", kern.flops() as f64 / 1e6);
        for fallback in [false, true] {
            FORCE_FALLBACK.store(fallback, Ordering::Relaxed);
            let mut best = f64::MAX;
            pool.install(|| {
                for _ in 0..200 {
                    let t = Instant::now();
                    kern.run(&x, &mut y, &mut scratch, threads);
                    best = best.min(t.elapsed().as_secs_f64());
                }
            });
            line += &format!(
                "  {} {:.3} ms {:6.1} GFLOP/s",
                if fallback { "gemm crate" } else { "ours" },
                best * 1e3,
                kern.flops() as f64 / best / 1e9
            );
        }
        FORCE_FALLBACK.store(false, Ordering::Relaxed);
        if !kern.is_pointwise() {
            let mut best = f64::MAX;
            for _ in 0..50 {
                let t = Instant::now();
                dejavu_engine::cpu::conv::im2col(
                    &x,
                    c,
                    input,
                    &p,
                    output,
                    &mut scratch,
                    kern.n(),
                    0,
                    oh,
                );
                best = best.min(t.elapsed().as_secs_f64());
            }
            line += &format!("  (its im2col alone {:.3} ms)", best * 1e3);
        }
        println!("{line}");
    }
}
