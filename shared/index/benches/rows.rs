//! The sequence matcher's input, as the mapper computes it: exact distance rows from the last
//! 1, 4 or 8 stored frames to every older place, over 1000 stored frames of 50176-d
//! (squeezenet pool5 at 227x227, ReLU-like), beside `knn`'s `detect_loops` on the same map
//! (the single-frame rule's screened search).
//!
//! `cargo bench -p dejavu-index --bench rows`

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use dejavu_index::{Map, MapSpec};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use std::time::Duration;

fn relu_normalised(rows: usize, dim: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v: Vec<f32> =
        (0..rows * dim).map(|_| rng.random_range(-1.0f32..1.0).max(0.0)).collect();
    for r in v.chunks_exact_mut(dim) {
        let n = r.iter().map(|x| x * x).sum::<f32>().sqrt();
        r.iter_mut().for_each(|x| *x /= n);
    }
    v
}

fn bench(c: &mut Criterion) {
    let (rows, dim) = (1000usize, 50176usize);
    let data = relu_normalised(rows, dim, 3);
    let mut map =
        Map::new(MapSpec { model: "bench".into(), layer: "pool5".into(), dim }).expect("map");
    for (s, d) in data.chunks_exact(dim).enumerate() {
        map.append(s as u64, 0, d).expect("append");
    }
    let mut g = c.benchmark_group(format!("distance_rows_{rows}x{dim}"));
    g.sample_size(10).measurement_time(Duration::from_secs(6)).warm_up_time(Duration::from_secs(1));
    for batch in [1usize, 4, 8] {
        let seqs: Vec<u64> = (rows - batch..rows).map(|s| s as u64).collect();
        g.throughput(Throughput::Elements(batch as u64));
        g.bench_with_input(BenchmarkId::new("batch", batch), &seqs, |b, seqs| {
            b.iter(|| black_box(map.distance_rows(seqs, 108).expect("rows")))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
