//! Network-input preprocessing of camera-sized frames: the Pillow-exact antialiased resize plus
//! the B,G,R planes, mean and scale (`Preprocessor::run_raw`, what the extractor runs per frame).
//!
//! `cargo bench -p dejavu-image --bench preprocess`

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use dejavu_image::Preprocessor;
use dejavu_net::{Preprocess, ResizeMode};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("preprocess");
    for (w, h) in [(640usize, 480usize), (1280, 720)] {
        // A deterministic textured frame (the resize cost does not depend on the content).
        let rgb: Vec<u8> =
            (0..w * h * 3).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
        let mut pre = Preprocessor::new(Preprocess {
            input_w: 227,
            input_h: 227,
            mean_bgr: [104.0, 117.0, 123.0],
            scale: 1.0,
            resize: ResizeMode::Whole,
        })
        .expect("valid preprocessing");
        let mut out = vec![0.0f32; pre.input_len()];
        g.bench_with_input(
            BenchmarkId::new("run_raw_to_227", format!("{w}x{h}")),
            &rgb,
            |b, rgb| {
                b.iter(|| {
                    pre.run_raw(black_box(rgb), w, h, "bench", &mut out).expect("preprocess")
                });
            },
        );
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
