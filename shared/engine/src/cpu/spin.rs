//! Helper threads that busy-wait for work while a batch-1 forward runs.
//!
//! A forward of one image is a chain of short parallel steps (50-500 us each). Rayon's idle
//! workers go to sleep within microseconds, and waking a sleeping thread on a VM costs a
//! vCPU wake-up (often 100-300 us): paid at almost every step, that doubled our median
//! forward time against the minimum. Here the helpers wait between the steps of a forward
//! ([`SpinPool::activate`]) without sleeping, and park only when no forward has come for 2 ms.
//! The waits (a helper's for the next step, the caller's for the step's last part) are
//! `crossbeam_utils::Backoff::snooze`: a few microseconds of spinning, then `yield_now`, which
//! gives the core to a runnable thread (the one a waiter waits for, on a busy machine) and
//! returns at once when there is none. Parts are claimed from a shared counter, so a helper
//! that is late (descheduled) leaves its parts to the threads that are running.

use std::cell::Cell;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering::SeqCst};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

use crossbeam_utils::{Backoff, CachePadded};

/// One parallel region: `parts` calls of `f`, claimed through `next`. The two counters every
/// worker writes are on cache lines of their own: a claim (`next`) does not take away the line
/// that the caller polls (`done`), nor a finished part the line the others claim from.
struct Job<'a> {
    f: &'a (dyn Fn(usize) + Sync),
    parts: usize,
    next: CachePadded<AtomicUsize>,
    done: CachePadded<AtomicUsize>,
    panicked: AtomicBool,
}

impl Job<'_> {
    /// Claims and runs parts until none is left; a panic is recorded, not propagated.
    fn work(&self) {
        loop {
            let p = self.next.fetch_add(1, SeqCst);
            if p >= self.parts {
                return;
            }
            if std::panic::catch_unwind(AssertUnwindSafe(|| (self.f)(p))).is_err() {
                self.panicked.store(true, SeqCst);
            }
            self.done.fetch_add(1, SeqCst);
        }
    }
}

/// What the caller and the helpers share. The two atomics polled in the hot waits are on cache
/// lines of their own: `epoch` (written by the caller, polled by the helpers between steps) and
/// `inside` (written by the helpers, polled by the caller at the end of a step); the rest is
/// written once per forward or less.
#[derive(Default)]
struct Shared {
    /// Bumped when a job is published and again when it is retired.
    epoch: CachePadded<AtomicU64>,
    /// The current job (`*const Job` with its lifetime erased), valid while the epoch is odd.
    job: AtomicPtr<()>,
    /// Helpers currently inside a job.
    inside: CachePadded<AtomicUsize>,
    /// A forward is running: spin instead of parking.
    active: AtomicBool,
    stop: AtomicBool,
    park: Mutex<()>,
    wake: Condvar,
}

/// `threads - 1` helper threads; the thread that calls [`SpinPool::run`] is the last worker.
pub struct SpinPool {
    shared: Arc<Shared>,
    helpers: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for SpinPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SpinPool({} helpers)", self.helpers.len())
    }
}

impl SpinPool {
    /// Starts `threads - 1` helpers (parked until [`Self::activate`]).
    pub fn new(threads: usize) -> std::io::Result<Self> {
        let shared = Arc::new(Shared::default());
        let mut helpers = Vec::new();
        for i in 1..threads.max(1) {
            let s = Arc::clone(&shared);
            helpers.push(
                std::thread::Builder::new()
                    .name(format!("dejavu-spin-{i}"))
                    .spawn(move || helper(&s))?,
            );
        }
        Ok(Self { shared, helpers })
    }

    /// Threads that run parts (the helpers and the caller).
    pub fn threads(&self) -> usize {
        self.helpers.len() + 1
    }

    /// Keeps the helpers spinning until the guard drops, and makes [`for_parts`] on this
    /// thread use this pool meanwhile.
    pub fn activate(&self) -> Active<'_> {
        {
            let _g = self.shared.park.lock().unwrap_or_else(|e| e.into_inner());
            self.shared.active.store(true, SeqCst);
        }
        self.shared.wake.notify_all();
        let prev = CURRENT.with(|c| c.replace(self as *const SpinPool));
        Active { pool: self, prev }
    }

    /// Runs `f(0..parts)` on the caller and the helpers; returns when all are done.
    pub fn run(&self, parts: usize, f: &(dyn Fn(usize) + Sync)) {
        if parts <= 1 || self.helpers.is_empty() {
            (0..parts).for_each(f);
            return;
        }
        let job = Job {
            f,
            parts,
            next: CachePadded::new(AtomicUsize::new(0)),
            done: CachePadded::new(AtomicUsize::new(0)),
            panicked: AtomicBool::new(false),
        };
        let sh = &*self.shared;
        sh.job.store(&job as *const Job<'_> as *mut (), SeqCst);
        sh.epoch.fetch_add(1, SeqCst); // odd: published
        job.work();
        let backoff = Backoff::new();
        while job.done.load(SeqCst) < parts {
            backoff.snooze();
        }
        sh.epoch.fetch_add(1, SeqCst); // even: retired
        // A helper that entered before the retirement may still touch the job's counters.
        backoff.reset();
        while sh.inside.load(SeqCst) != 0 {
            backoff.snooze();
        }
        assert!(!job.panicked.load(SeqCst), "a part of a parallel step panicked");
    }
}

impl Drop for SpinPool {
    fn drop(&mut self) {
        {
            let _g = self.shared.park.lock().unwrap_or_else(|e| e.into_inner());
            self.shared.stop.store(true, SeqCst);
        }
        self.shared.wake.notify_all();
        for h in self.helpers.drain(..) {
            let _ = h.join();
        }
    }
}

/// See [`SpinPool::activate`].
pub struct Active<'a> {
    pool: &'a SpinPool,
    prev: *const SpinPool,
}

impl Drop for Active<'_> {
    fn drop(&mut self) {
        self.pool.shared.active.store(false, SeqCst);
        CURRENT.with(|c| c.set(self.prev));
    }
}

fn helper(sh: &Shared) {
    let mut seen = sh.epoch.load(SeqCst);
    // Between the steps of a forward: spin, then yield (the core to a runnable thread).
    let backoff = Backoff::new();
    loop {
        if sh.stop.load(SeqCst) {
            return;
        }
        if !sh.active.load(SeqCst) {
            // Forwards often come back to back (a benchmark, a stream of frames): stay awake a
            // little before parking, so that the next one finds the helper running for its
            // first step instead of waking it (a vCPU wake-up, 100 us or more). Yielding, not
            // spinning: another process's runnable thread (the mapper beside the extractor)
            // gets the core meanwhile.
            let t0 = std::time::Instant::now();
            while !sh.active.load(SeqCst) && !sh.stop.load(SeqCst) && t0.elapsed() < LINGER {
                std::thread::yield_now();
            }
            backoff.reset();
            if sh.active.load(SeqCst) {
                continue;
            }
            let g = sh.park.lock().unwrap_or_else(|e| e.into_inner());
            let _g = sh
                .wake
                .wait_while(g, |_| !sh.active.load(SeqCst) && !sh.stop.load(SeqCst))
                .unwrap_or_else(|e| e.into_inner());
            continue;
        }
        let e = sh.epoch.load(SeqCst);
        if e == seen || e.is_multiple_of(2) {
            backoff.snooze();
            continue;
        }
        backoff.reset();
        seen = e;
        sh.inside.fetch_add(1, SeqCst);
        // Still the job we saw published? (If it was retired meanwhile, its owner may be
        // gone; the owner waits for `inside` only after retiring.)
        if sh.epoch.load(SeqCst) == e {
            let job = sh.job.load(SeqCst) as *const Job<'_>;
            // SAFETY: the job is published (odd epoch, checked after entering), and its
            // owner does not return before `inside` drops back to zero.
            unsafe { (*job).work() };
        }
        sh.inside.fetch_sub(1, SeqCst);
    }
}

/// How long a helper spins after a forward before it parks.
const LINGER: std::time::Duration = std::time::Duration::from_millis(2);

thread_local! {
    /// The pool activated on this thread, if any.
    static CURRENT: Cell<*const SpinPool> = const { Cell::new(std::ptr::null()) };
}

/// Runs `f(part)` for every part in `0..parts`: on the spin pool activated on this thread
/// (a batch-1 forward), else on the current rayon pool (work-stealing).
pub fn for_parts(parts: usize, f: impl Fn(usize) + Sync) {
    match parts {
        0 => {}
        1 => f(0),
        _ => {
            let pool = CURRENT.with(|c| c.get());
            if pool.is_null() {
                use rayon::prelude::*;
                (0..parts).into_par_iter().for_each(&f);
            } else {
                // SAFETY: set by `activate` for the guard's lifetime, which outlives this call
                // on this thread.
                unsafe { (*pool).run(parts, &f) };
            }
        }
    }
}

/// [`for_parts`] over the consecutive `chunk`-sized pieces of `data` (the last one shorter):
/// `f(index, piece)`.
pub fn for_chunks(data: &mut [f32], chunk: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    let chunk = chunk.max(1);
    let (len, ptr) = (data.len(), SendPtr(data.as_mut_ptr()));
    let ptr = &ptr;
    for_parts(len.div_ceil(chunk), |i| {
        let lo = i * chunk;
        // SAFETY: the pieces [lo, lo + chunk) ∩ [0, len) are disjoint, one per part.
        let piece = unsafe { std::slice::from_raw_parts_mut(ptr.0.add(lo), chunk.min(len - lo)) };
        f(i, piece);
    });
}

struct SendPtr(*mut f32);
// SAFETY: only used to hand disjoint pieces of one slice to the parts of a region.
unsafe impl Sync for SendPtr {}
