//! The matcher's cost per frame at map sizes of 10^3..10^5 places (the distance row given):
//! `cargo bench -p dejavu-sequence --bench matcher`.
//!
//! `sequence_peek` decides a frame that is not taken in (a frame that is not a keyframe: the
//! parked robot's case) with `SequenceMatcher::peek`, beside its peer, a push on a copy of the
//! matcher's state (`copy_and_push`), after 16 frames taken in.
//!
//! Two groups of each work: in wall time (criterion's default), and with the suffix `_cpu`
//! in the bench thread's CPU time (`CLOCK_THREAD_CPUTIME_ID`), which other
//! processes on a loaded machine do not inflate by taking the core away (they still share its
//! caches and memory bandwidth). On a quiet machine the two agree.
//!
//! `sparse_push` and `sparse_push_cpu`: the sparse matcher ([`SparseMatcher`]) at 10^4..10^6
//! places, each a random unit vector of 256 f32 values; the query frames are noisy copies of
//! consecutive places (a revisit), their candidates the exact 32 nearest places computed
//! before the measurement (the index's query is not timed: the figure is the matcher's own
//! cost), and the distance callback an exact Euclidean distance to the stored vector (timed:
//! it is the matcher's re-scoring).

use std::time::Duration;

use criterion::measurement::{Measurement, ValueFormatter};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use dejavu_sequence::{Params, SPARSE_CANDIDATES, SequenceMatcher, SparseMatcher};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn push<M: Measurement>(c: &mut Criterion<M>, name: &str) {
    let mut group = c.benchmark_group(name);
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

fn peek<M: Measurement>(c: &mut Criterion<M>, name: &str) {
    let mut group = c.benchmark_group(name);
    for places in [10_000usize, 100_000] {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let rows: Vec<Vec<f32>> =
            (0..17).map(|_| (0..places).map(|_| rng.random_range(0.3f32..1.3)).collect()).collect();
        let mut m = SequenceMatcher::new(Params::default()).expect("params");
        for r in &rows[..16] {
            m.push(r).expect("row");
        }
        let looked = &rows[16];
        group.bench_with_input(BenchmarkId::new("peek", places), &places, |b, _| {
            b.iter(|| m.peek(looked).expect("row"))
        });
        group.bench_with_input(BenchmarkId::new("copy_and_push", places), &places, |b, _| {
            b.iter(|| m.clone().push(looked).expect("row"))
        });
    }
    group.finish();
}

/// Dimension of the bench's vectors.
const DIM: usize = 256;

/// `n` random unit vectors of `DIM` values, row after row.
fn unit_vectors(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    let mut v: Vec<f32> = (0..n * DIM).map(|_| rng.random_range(-1f32..1.0)).collect();
    for row in v.chunks_exact_mut(DIM) {
        let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        row.iter_mut().for_each(|x| *x /= norm);
    }
    v
}

/// Euclidean distance, in 16 lanes, compiled for the widest vectors this CPU has (as the
/// map's exact distance is).
fn l2(a: &[f32], b: &[f32]) -> f32 {
    dejavu_simd::simd(
        #[inline(always)]
        || l2_lanes(a, b),
    )
}

#[inline(always)]
fn l2_lanes(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    for (x, y) in a.chunks_exact(16).zip(b.chunks_exact(16)) {
        for ((s, &p), &q) in acc.iter_mut().zip(x).zip(y) {
            let d = p - q;
            *s += d * d;
        }
    }
    acc.iter().sum::<f32>().sqrt()
}

fn sparse_push<M: Measurement>(c: &mut Criterion<M>, name: &str) {
    let mut group = c.benchmark_group(name);
    for places in [10_000usize, 100_000, 1_000_000] {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let map = unit_vectors(&mut rng, places);
        // 16 frames revisiting places 1000.., each a noisy copy of its place
        let noise = unit_vectors(&mut rng, 16);
        let mut frames = vec![0f32; 16 * DIM];
        for (i, q) in frames.chunks_exact_mut(DIM).enumerate() {
            let p = &map[(1_000 + i) * DIM..(1_001 + i) * DIM];
            for ((x, &a), &e) in q.iter_mut().zip(p).zip(&noise[i * DIM..(i + 1) * DIM]) {
                *x = a + 0.8 * e;
            }
            let norm = q.iter().map(|x| x * x).sum::<f32>().sqrt();
            q.iter_mut().for_each(|x| *x /= norm);
        }
        let candidates: Vec<Vec<(usize, f32)>> = frames
            .chunks_exact(DIM)
            .map(|q| {
                let mut all: Vec<(usize, f32)> =
                    map.chunks_exact(DIM).map(|r| l2(q, r)).enumerate().collect();
                all.select_nth_unstable_by(SPARSE_CANDIDATES, |a, b| a.1.total_cmp(&b.1));
                all.truncate(SPARSE_CANDIDATES);
                all
            })
            .collect();
        let mut m = SparseMatcher::new(Params::default()).expect("params");
        let mut i = 0;
        group.bench_with_input(BenchmarkId::from_parameter(places), &places, |b, _| {
            b.iter(|| {
                i = (i + 1) % 16;
                let q = &frames[i * DIM..(i + 1) * DIM];
                m.push(places, &candidates[i], |j| l2(q, &map[j * DIM..(j + 1) * DIM]))
                    .expect("frame")
            })
        });
    }
    group.finish();
}

fn wall(c: &mut Criterion) {
    push(c, "sequence_push");
    peek(c, "sequence_peek");
    sparse_push(c, "sparse_push");
}

fn cpu(c: &mut Criterion<ThreadCpu>) {
    push(c, "sequence_push_cpu");
    peek(c, "sequence_peek_cpu");
    sparse_push(c, "sparse_push_cpu");
}

/// The calling thread's CPU time, in nanoseconds.
struct ThreadCpu;

fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_THREAD_CPUTIME_ID is always supported
    // on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID)");
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

impl Measurement for ThreadCpu {
    type Intermediate = u64;
    type Value = u64;
    fn start(&self) -> u64 {
        thread_cpu_ns()
    }
    fn end(&self, start: u64) -> u64 {
        thread_cpu_ns() - start
    }
    fn add(&self, a: &u64, b: &u64) -> u64 {
        a + b
    }
    fn zero(&self) -> u64 {
        0
    }
    fn to_f64(&self, v: &u64) -> f64 {
        *v as f64
    }
    fn formatter(&self) -> &dyn ValueFormatter {
        &Nanos
    }
}

/// Nanoseconds shown in ns / µs / ms, as criterion shows wall time.
struct Nanos;

impl ValueFormatter for Nanos {
    fn scale_values(&self, typical: f64, values: &mut [f64]) -> &'static str {
        let (div, unit) = match typical {
            t if t < 1e3 => (1.0, "ns"),
            t if t < 1e6 => (1e3, "µs"),
            _ => (1e6, "ms"),
        };
        values.iter_mut().for_each(|v| *v /= div);
        unit
    }
    fn scale_throughputs(&self, _: f64, t: &Throughput, values: &mut [f64]) -> &'static str {
        let n = match t {
            Throughput::Elements(n) | Throughput::Bytes(n) | Throughput::BytesDecimal(n) => *n,
            _ => 1,
        } as f64;
        values.iter_mut().for_each(|v| *v = n * 1e9 / *v);
        "elements/s"
    }
    fn scale_for_machines(&self, _: &mut [f64]) -> &'static str {
        "ns"
    }
}

criterion_group!(wall_time, wall);
criterion_group! {
    name = cpu_time;
    config = Criterion::default().with_measurement(ThreadCpu).warm_up_time(Duration::from_secs(1));
    targets = cpu
}
criterion_main!(wall_time, cpu_time);
