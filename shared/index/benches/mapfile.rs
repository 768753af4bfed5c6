//! Cost of an acknowledged insert into a `DurableMap` (validate, write, flush policy, add to
//! the in-memory map) for 9216-d descriptors, under each flush policy. Each iteration inserts
//! 100 records into a fresh map file in a temporary directory (created and removed outside the
//! timing). The fsync cost depends on the disk: record the machine with the numbers. The
//! `with_links` group does what the mapper does on a looping route that closes every frame:
//! after each batch of 4 inserts, the batch's 4 closures' links (`DurableMap::add_links`, one
//! write and, under `every_record`, one more fsync).
//!
//! `cargo bench -p dejavu-index --bench mapfile`

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use dejavu_index::{DurableMap, FlushPolicy, Link, MapSpec};
use std::time::Duration;

const DIM: usize = 9216;
const PER_ITER: u64 = 100;

fn bench(c: &mut Criterion) {
    let spec = MapSpec { model: "bench".into(), layer: "pool5".into(), dim: DIM };
    let desc: Vec<f32> = (0..DIM).map(|i| (i as f32 * 0.37).sin() / 48.0).collect();
    let mut g = c.benchmark_group(format!("insert_{DIM}d"));
    g.sample_size(10)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500));
    g.throughput(Throughput::Elements(PER_ITER));
    for policy in ["every_record", "every_n:32", "interval:100ms", "never"] {
        let p: FlushPolicy = policy.parse().expect("policy");
        g.bench_function(policy, |b| {
            b.iter_batched(
                || {
                    let dir = tempfile::tempdir().expect("tempdir");
                    let (m, _) =
                        DurableMap::open(dir.path().join("bench.djv"), &spec, p).expect("open");
                    (dir, m)
                },
                |(dir, mut m)| {
                    for s in 0..PER_ITER {
                        m.insert(s, s, &desc).expect("insert");
                    }
                    (dir, m)
                },
                BatchSize::PerIteration,
            );
        });
    }
    g.finish();
    let mut g = c.benchmark_group(format!("with_links_{DIM}d"));
    g.sample_size(10)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500));
    g.throughput(Throughput::Elements(PER_ITER));
    for policy in ["every_record", "never"] {
        let p: FlushPolicy = policy.parse().expect("policy");
        g.bench_function(policy, |b| {
            b.iter_batched(
                || {
                    let dir = tempfile::tempdir().expect("tempdir");
                    let (m, _) =
                        DurableMap::open(dir.path().join("bench.djv"), &spec, p).expect("open");
                    (dir, m)
                },
                |(dir, mut m)| {
                    for s in 0..PER_ITER {
                        m.insert(s, s, &desc).expect("insert");
                        if s % 4 == 3 {
                            let links: Vec<Link> = (s - 3..=s)
                                .filter(|&q| q > 0)
                                .map(|q| Link { seq: q, to: q / 2 })
                                .collect();
                            m.add_links(&links).expect("links");
                        }
                    }
                    (dir, m)
                },
                BatchSize::PerIteration,
            );
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
