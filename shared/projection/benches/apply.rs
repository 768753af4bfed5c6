//! The apply step: one SqueezeNet pool5 descriptor (50 176 values) to D values on the calling
//! thread (the extractor's per-frame cost), and a batch of 256 with the rayon pool (`dejavu eval`).
//! `cargo bench -p dejavu-projection --bench apply`

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use dejavu_projection::{Purpose, random_orthogonal};

const INPUT: usize = 50_176;

fn purpose() -> Purpose {
    Purpose { model: "bench".into(), layer: "pool5".into(), training: "bench".into() }
}

fn bench(c: &mut Criterion) {
    let x: Vec<f32> = (0..INPUT * 256).map(|i| ((i as f32) * 0.618).fract()).collect();
    let mut g = c.benchmark_group("apply");
    g.sample_size(20);
    for dim in [64usize, 128, 256] {
        let p = match random_orthogonal(INPUT, dim, 1, false, false, purpose()) {
            Ok(p) => p,
            Err(e) => panic!("bench projection: {e}"),
        };
        let mut out = vec![0.0; dim];
        g.bench_with_input(BenchmarkId::new("one", dim), &dim, |b, _| {
            b.iter(|| p.apply_into(&x[..INPUT], &mut out))
        });
        g.bench_with_input(BenchmarkId::new("batch256", dim), &dim, |b, _| {
            b.iter(|| p.apply_batch(&x))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
