//! The matcher's cost per frame at map sizes of 10^3..10^5 places (the distance row given):
//! `cargo bench -p dejavu-sequence --bench matcher`.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use dejavu_sequence::{Params, SequenceMatcher};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn per_frame(c: &mut Criterion) {
    let mut group = c.benchmark_group("sequence_push");
    for places in [1_000usize, 10_000, 100_000] {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let rows: Vec<Vec<f32>> =
            (0..16).map(|_| (0..places).map(|_| rng.random_range(0.3f32..1.3)).collect()).collect();
        let mut m = SequenceMatcher::new(Params::default()).expect("params");
        let mut i = 0;
        group.bench_with_input(BenchmarkId::from_parameter(places), &places, |b, _| {
            b.iter(|| {
                i = (i + 1) % rows.len();
                m.push(&rows[i]).expect("row")
            })
        });
    }
    group.finish();
}

criterion_group!(benches, per_frame);
criterion_main!(benches);
