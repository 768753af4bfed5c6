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

use std::time::Duration;

use criterion::measurement::{Measurement, ValueFormatter};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use dejavu_sequence::{Params, SequenceMatcher};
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

fn wall(c: &mut Criterion) {
    push(c, "sequence_push");
    peek(c, "sequence_peek");
}

fn cpu(c: &mut Criterion<ThreadCpu>) {
    push(c, "sequence_push_cpu");
    peek(c, "sequence_peek_cpu");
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
