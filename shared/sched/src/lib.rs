//! Where the services' threads run (Linux): CPU affinity and the scheduler slice of the thread
//! that waits for a wake-up, as the config's `[cpu]` section asks (`configs/default.toml`
//! documents the keys; `docs/algorithms/pipeline.md`, "CPU layout", says why and what it buys).
//!
//! Affinity is `sched_setaffinity` on one thread; threads it creates afterwards inherit it, so a
//! service pins its main thread before it starts its pools. The slice is the Linux ≥ 6.12 EEVDF
//! request (`sched_setattr` with `sched_runtime` for a normal task): a woken thread with a
//! shorter slice than the running one preempts it at once instead of waiting for the tick.
//! Older kernels ignore it, which [`set_current_slice`] reports.

#![warn(missing_docs)]

use rustix::thread::{CpuSet, Pid, sched_getaffinity, sched_setaffinity};

/// Why a thread could not be placed as asked.
#[derive(Debug, thiserror::Error)]
pub enum SchedError {
    /// A CPU number beyond what a CPU set can hold.
    #[error("{key} = {cpus:?}: CPU {cpu} is beyond the {max} CPUs a set can name")]
    TooLarge {
        /// The config key.
        key: String,
        /// The CPUs it lists.
        cpus: Vec<usize>,
        /// The CPU out of range.
        cpu: usize,
        /// CPUs a set can name.
        max: usize,
    },
    /// CPUs the process may not use.
    #[error("{key} = {cpus:?}: not among the CPUs this process may use ({allowed:?})")]
    NotAllowed {
        /// The config key.
        key: String,
        /// The CPUs it lists.
        cpus: Vec<usize>,
        /// The CPUs the process may use.
        allowed: Vec<usize>,
    },
    /// The kernel refused the affinity.
    #[error("{key} = {cpus:?}: cannot set the affinity of thread {tid}: {source}")]
    Affinity {
        /// The config key.
        key: String,
        /// The CPUs it lists.
        cpus: Vec<usize>,
        /// The thread.
        tid: i32,
        /// The kernel's error.
        source: std::io::Error,
    },
    /// The kernel refused the slice request.
    #[error("{key} = {us} µs: cannot request the slice: {source}")]
    Slice {
        /// The config key.
        key: String,
        /// The slice asked for, µs.
        us: u64,
        /// The kernel's error.
        source: std::io::Error,
    },
    /// The process's CPU set cannot be read.
    #[error("cannot read the CPUs this process may use: {0}")]
    Read(std::io::Error),
    /// The process's threads cannot be listed.
    #[error("cannot list this process's threads (/proc/self/task): {0}")]
    Threads(std::io::Error),
}

fn cpu_set(key: &str, cpus: &[usize]) -> Result<CpuSet, SchedError> {
    let mut set = CpuSet::new();
    for &cpu in cpus {
        if cpu >= CpuSet::MAX_CPU {
            return Err(SchedError::TooLarge {
                key: key.to_owned(),
                cpus: cpus.to_vec(),
                cpu,
                max: CpuSet::MAX_CPU,
            });
        }
        set.set(cpu);
    }
    Ok(set)
}

fn list(set: &CpuSet) -> Vec<usize> {
    (0..CpuSet::MAX_CPU).filter(|&c| set.is_set(c)).collect()
}

/// The CPUs the calling thread may run on.
pub fn current_affinity() -> Result<Vec<usize>, SchedError> {
    sched_getaffinity(None).map(|s| list(&s)).map_err(|e| SchedError::Read(e.into()))
}

/// The CPUs thread `tid` (of any process this user may inspect) may run on.
pub fn thread_affinity(tid: i32) -> Result<Vec<usize>, SchedError> {
    sched_getaffinity(Pid::from_raw(tid)).map(|s| list(&s)).map_err(|e| SchedError::Read(e.into()))
}

/// Checks that every CPU of `cpus` (the value of config key `key`) is one this process may
/// use, so that a bad layout is refused before any service starts.
pub fn check(key: &str, cpus: &[usize]) -> Result<(), SchedError> {
    cpu_set(key, cpus)?;
    let allowed = current_affinity()?;
    if cpus.iter().all(|c| allowed.contains(c)) {
        Ok(())
    } else {
        Err(SchedError::NotAllowed { key: key.to_owned(), cpus: cpus.to_vec(), allowed })
    }
}

/// Restricts the calling thread, and the threads it creates from now on, to `cpus` (config key
/// `key`, named in the error). Nothing changes for an empty list.
pub fn pin_current_thread(key: &str, cpus: &[usize]) -> Result<(), SchedError> {
    pin(key, cpus, None)
}

/// Restricts every thread of this process but the calling one to `cpus` (threads that
/// libraries started before the layout was applied); returns how many were moved. Nothing
/// changes for an empty list.
pub fn pin_other_threads(key: &str, cpus: &[usize]) -> Result<usize, SchedError> {
    if cpus.is_empty() {
        return Ok(0);
    }
    let me = rustix::thread::gettid().as_raw_nonzero().get();
    let tasks = std::fs::read_dir("/proc/self/task").map_err(SchedError::Threads)?;
    let mut moved = 0;
    for t in tasks.flatten() {
        let Some(tid) = t.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) else {
            continue;
        };
        if tid == me {
            continue;
        }
        match pin(key, cpus, Pid::from_raw(tid)) {
            Ok(()) => moved += 1,
            // The thread ended meanwhile.
            Err(SchedError::Affinity { source, .. })
                if source.raw_os_error() == Some(libc::ESRCH) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(moved)
}

/// Restricts every thread of this process, and those it creates from now on, to `cpus`
/// ([`pin_current_thread`] and [`pin_other_threads`]). Nothing changes for an empty list.
pub fn pin_process(key: &str, cpus: &[usize]) -> Result<(), SchedError> {
    pin_current_thread(key, cpus)?;
    pin_other_threads(key, cpus).map(|_| ())
}

fn pin(key: &str, cpus: &[usize], tid: Option<Pid>) -> Result<(), SchedError> {
    if cpus.is_empty() {
        return Ok(());
    }
    let set = cpu_set(key, cpus)?;
    sched_setaffinity(tid, &set).map_err(|e| SchedError::Affinity {
        key: key.to_owned(),
        cpus: cpus.to_vec(),
        tid: tid.map_or_else(
            || rustix::thread::gettid().as_raw_nonzero().get(),
            |p| p.as_raw_nonzero().get(),
        ),
        source: e.into(),
    })
}

/// `struct sched_attr` of `sched_setattr(2)` (the first version's fields; `size` says which).
#[repr(C)]
#[derive(Default)]
struct SchedAttr {
    size: u32,
    policy: u32,
    flags: u64,
    nice: i32,
    priority: u32,
    runtime: u64,
    deadline: u64,
    period: u64,
}

/// What the kernel made of a slice request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Slice {
    /// The thread now has this slice (µs; the kernel clamps requests to 100 µs - 100 ms).
    Set(u64),
    /// The kernel took the call but keeps its own slice (before Linux 6.12).
    Ignored,
}

/// Requests a scheduler slice of `us` µs for the calling thread, keeping its policy (normal)
/// and nice value (config key `key`, named in the error). `0` restores the kernel's default.
pub fn set_current_slice(key: &str, us: u64) -> Result<Slice, SchedError> {
    let err = |source: std::io::Error| SchedError::Slice { key: key.to_owned(), us, source };
    let mut attr = get_attr().map_err(err)?;
    attr.size = std::mem::size_of::<SchedAttr>() as u32;
    attr.flags = 0;
    attr.runtime = us.saturating_mul(1000);
    // SAFETY: `attr` is a valid `struct sched_attr` of `attr.size` bytes; pid 0 = this thread.
    let rc = unsafe { libc::syscall(libc::SYS_sched_setattr, 0, &attr as *const SchedAttr, 0) };
    if rc != 0 {
        return Err(err(std::io::Error::last_os_error()));
    }
    let now = get_attr().map_err(err)?;
    Ok(if us == 0 || now.runtime != 0 { Slice::Set(now.runtime / 1000) } else { Slice::Ignored })
}

/// The calling thread's current slice in µs (0 where the kernel has none to report).
pub fn current_slice() -> Result<u64, SchedError> {
    get_attr().map(|a| a.runtime / 1000).map_err(|e| SchedError::Slice {
        key: "(read)".into(),
        us: 0,
        source: e,
    })
}

fn get_attr() -> std::io::Result<SchedAttr> {
    let mut attr = SchedAttr::default();
    let size = std::mem::size_of::<SchedAttr>() as u32;
    // SAFETY: `attr` has room for `size` bytes; pid 0 = this thread; flags must be 0.
    let rc =
        unsafe { libc::syscall(libc::SYS_sched_getattr, 0, &mut attr as *mut SchedAttr, size, 0) };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(attr)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One test at a time: one of them moves every other thread of the test process.
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

    #[test]
    fn a_pinned_thread_and_its_children_run_where_asked() {
        let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        let before = current_affinity().expect("affinity");
        let Some(&first) = before.first() else { panic!("no CPU") };
        std::thread::spawn(move || {
            pin_current_thread("cpu.test", &[first]).expect("pin");
            assert_eq!(current_affinity().expect("read"), vec![first]);
            // A thread started afterwards inherits it.
            let child = std::thread::spawn(current_affinity).join().expect("join").expect("read");
            assert_eq!(child, vec![first]);
        })
        .join()
        .expect("join");
        // Other threads are untouched.
        assert_eq!(current_affinity().expect("read"), before);
    }

    #[test]
    fn other_threads_are_moved_and_the_caller_is_not() {
        let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        let before = current_affinity().expect("affinity");
        let Some(&last) = before.last() else { panic!("no CPU") };
        let (tx, rx) = std::sync::mpsc::channel();
        let (stop_tx, stop_rx) = std::sync::mpsc::channel::<()>();
        let worker = std::thread::spawn(move || {
            tx.send(rustix::thread::gettid().as_raw_nonzero().get()).expect("send");
            let _ = stop_rx.recv();
        });
        let tid = rx.recv().expect("tid");
        // The test harness's threads are moved too, and moved back below.
        let moved = pin_other_threads("cpu.test", &[last]).expect("pin others");
        assert!(moved >= 1);
        assert_eq!(thread_affinity(tid).expect("read"), vec![last]);
        assert_eq!(current_affinity().expect("read"), before, "the caller keeps its CPUs");
        pin_other_threads("cpu.test", &before).expect("restore");
        let _ = stop_tx.send(());
        worker.join().expect("join");
    }

    #[test]
    fn a_cpu_this_process_may_not_use_is_refused_naming_the_key() {
        let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        let e = check("cpu.mapper", &[100_000]).expect_err("too large");
        assert!(e.to_string().contains("cpu.mapper") && e.to_string().contains("100000"), "{e}");
        let allowed = current_affinity().expect("affinity");
        let absent =
            (0..CpuSet::MAX_CPU).find(|c| !allowed.contains(c)).expect("a CPU not allowed");
        let e = check("cpu.ingest", &[absent]).expect_err("not allowed");
        assert!(e.to_string().contains("cpu.ingest") && e.to_string().contains("not among"), "{e}");
        std::thread::spawn(move || {
            let e = pin_current_thread("cpu.extractor", &[absent]).expect_err("no such CPU");
            assert!(e.to_string().contains("cpu.extractor"), "{e}");
        })
        .join()
        .expect("join");
        check("cpu.ingest", &allowed).expect("the allowed CPUs pass");
        check("cpu.ingest", &[]).expect("no pinning passes");
    }

    #[test]
    fn a_slice_request_is_applied_or_reported_as_ignored() {
        let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        std::thread::spawn(|| match set_current_slice("cpu.extractor_slice_us", 200) {
            // A sandbox may refuse the call (seccomp): then the error names the key and the cause.
            Err(e) => {
                let text = e.to_string();
                assert!(text.contains("cpu.extractor_slice_us") && text.contains("200"), "{text}");
                eprintln!("the slice request was refused here: {text}");
            }
            Ok(Slice::Set(us)) => {
                assert_eq!(us, 200);
                assert_eq!(current_slice().expect("read"), 200);
                // 0: back to the kernel's default.
                assert!(matches!(set_current_slice("cpu.extractor_slice_us", 0).expect("reset"), Slice::Set(d) if d != 200));
            }
            Ok(Slice::Ignored) => eprintln!("kernel before 6.12: the slice request is ignored"),
        })
        .join()
        .expect("join");
    }
}
