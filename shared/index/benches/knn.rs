//! Exact k-NN over maps of 10 000 descriptors of 9216-d (squeezenet/AlexNet pool5 size) and
//! 1000-d: one query (the mapper's per-frame loop test) and a batch of 100 (offline evaluation).
//! Then the mapper's loop test as `scripts/bench-pipeline.sh` runs it: 1000 stored frames of
//! 50176-d (squeezenet pool5 at 227x227), ReLU-like, the last 1, 4 or 8 tested in one pass.
//!
//! `cargo bench -p dejavu-index --bench knn`

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use dejavu_index::{Map, MapSpec, MatRef, knn};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use std::time::Duration;

const MAP_ROWS: usize = 10_000;

fn normalised(rows: usize, dim: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v: Vec<f32> = (0..rows * dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    for r in v.chunks_exact_mut(dim) {
        let n = r.iter().map(|x| x * x).sum::<f32>().sqrt();
        r.iter_mut().for_each(|x| *x /= n);
    }
    v
}

fn bench(c: &mut Criterion) {
    for dim in [9216usize, 1000] {
        let refs = normalised(MAP_ROWS, dim, 1);
        let queries = normalised(100, dim, 2);
        let r = MatRef::new(&refs, MAP_ROWS, dim).expect("refs");
        let mut map =
            Map::new(MapSpec { model: "bench".into(), layer: "bench".into(), dim }).expect("map");
        for (s, d) in refs.chunks_exact(dim).enumerate() {
            map.append(s as u64, 0, d).expect("append");
        }
        let mut g = c.benchmark_group(format!("knn_{MAP_ROWS}x{dim}"));
        g.sample_size(10)
            .measurement_time(Duration::from_secs(if dim > 5000 { 8 } else { 4 }))
            .warm_up_time(Duration::from_secs(1));
        for nq in [1usize, 100] {
            let q = MatRef::new(&queries[..nq * dim], nq, dim).expect("queries");
            g.throughput(Throughput::Elements(nq as u64));
            g.bench_with_input(BenchmarkId::new("knn_k1", nq), &q, |b, q| {
                b.iter(|| black_box(knn(*q, r, 1, |_, _| true).expect("knn")))
            });
        }
        // The mapper's path: one query against the map's contiguous storage with cached norms.
        g.throughput(Throughput::Elements(1));
        let one = &queries[..dim];
        g.bench_function("map_knn_by_descriptor_k1", |b| {
            b.iter(|| black_box(map.knn_by_descriptor(one, 1).expect("knn")))
        });
        g.bench_function("map_detect_loop_last_frame", |b| {
            b.iter(|| black_box(map.detect_loop((MAP_ROWS - 1) as u64, 100, 1.0).expect("detect")))
        });
        g.finish();
    }
    pipeline_loop_test(c);
}

fn pipeline_loop_test(c: &mut Criterion) {
    let (rows, dim) = (1000usize, 50176usize);
    let mut data = normalised(rows, dim, 3);
    for r in data.chunks_exact_mut(dim) {
        r.iter_mut().for_each(|x| *x = x.max(0.0));
        let n = r.iter().map(|x| x * x).sum::<f32>().sqrt();
        r.iter_mut().for_each(|x| *x /= n);
    }
    let mut map =
        Map::new(MapSpec { model: "bench".into(), layer: "pool5".into(), dim }).expect("map");
    for (s, d) in data.chunks_exact(dim).enumerate() {
        map.append(s as u64, 0, d).expect("append");
    }
    let mut g = c.benchmark_group(format!("detect_loops_{rows}x{dim}"));
    g.sample_size(10).measurement_time(Duration::from_secs(6)).warm_up_time(Duration::from_secs(1));
    for batch in [1usize, 4, 8] {
        let seqs: Vec<u64> = (rows - batch..rows).map(|s| s as u64).collect();
        g.throughput(Throughput::Elements(batch as u64));
        g.bench_with_input(BenchmarkId::new("batch", batch), &seqs, |b, seqs| {
            b.iter(|| black_box(map.detect_loops(seqs, 108, 0.7).expect("detect")))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
