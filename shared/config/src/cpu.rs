//! The `[cpu]` table and the layout policy: where each service's threads run.

use serde::{Deserialize, Serialize};

/// Where each service's threads run (CPU numbers; an empty list leaves them to the kernel), or
/// `split`: the layout derived from the CPUs the process may use ([`CpuConfig::resolved`]).
/// Applied by each service at start (dejavu-sched); `dejavu up` refuses CPUs it may not use.
#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct CpuConfig {
    /// With 2 or more CPUs: ingest and the extractor's main thread on the last one, the
    /// extractor's workers and the mapper on the others (with the lists below empty).
    pub split: bool,
    /// Every thread of the ingest process.
    pub ingest: Vec<usize>,
    /// The extractor's main thread: it waits for frames and runs its share of each forward pass.
    /// On the CPU of `ingest`, a frame's wake-up is a switch on the sender's CPU instead of
    /// waking an idle one (docs/algorithms/pipeline.md, "CPU layout").
    pub extractor: Vec<usize>,
    /// The extractor's other threads (the engine's workers).
    pub extractor_workers: Vec<usize>,
    /// Every thread of the mapper process (its search pool included).
    pub mapper: Vec<usize>,
    /// Scheduler slice requested for the extractor's main thread, in µs (Linux >= 6.12; 0 = the
    /// kernel's default): shorter than the running task's, a woken extractor preempts it at once.
    pub extractor_slice_us: u64,
}

/// The CPUs each service's threads are given (empty: left to the kernel).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct CpuLayout {
    /// Every thread of the ingest process.
    pub ingest: Vec<usize>,
    /// The extractor's main thread.
    pub extractor: Vec<usize>,
    /// The extractor's other threads (the engine's workers).
    pub extractor_workers: Vec<usize>,
    /// Every thread of the mapper process.
    pub mapper: Vec<usize>,
}

impl CpuLayout {
    /// Each list with its config key.
    pub fn keyed(&self) -> [(&'static str, &[usize]); 4] {
        [
            ("cpu.ingest", &self.ingest),
            ("cpu.extractor", &self.extractor),
            ("cpu.extractor_workers", &self.extractor_workers),
            ("cpu.mapper", &self.mapper),
        ]
    }
}

impl CpuConfig {
    /// The CPU lists as written.
    pub fn lists(&self) -> CpuLayout {
        CpuLayout {
            ingest: self.ingest.clone(),
            extractor: self.extractor.clone(),
            extractor_workers: self.extractor_workers.clone(),
            mapper: self.mapper.clone(),
        }
    }

    /// The layout for a process that may use `allowed` (sorted CPU numbers): the lists as
    /// given, or with `split` and 2+ CPUs, ingest and the extractor's main thread on the last
    /// CPU and the rest on the others; with one CPU, `split` leaves everything to the kernel.
    pub fn resolved(&self, allowed: &[usize]) -> CpuLayout {
        match (self.split, allowed.split_last()) {
            (true, Some((&last, rest))) if !rest.is_empty() => CpuLayout {
                ingest: vec![last],
                extractor: vec![last],
                extractor_workers: rest.to_vec(),
                mapper: rest.to_vec(),
            },
            (true, _) => CpuLayout::default(),
            (false, _) => self.lists(),
        }
    }
}

/// Largest CPU number a `[cpu]` list may name (the kernel's CPU set size).
pub const MAX_CPU: usize = 1024;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_puts_ingest_and_the_receiver_on_the_last_cpu() {
        let split = CpuConfig { split: true, ..CpuConfig::default() };
        let l = split.resolved(&[0, 1]);
        assert_eq!(
            (l.ingest, l.extractor, l.extractor_workers, l.mapper),
            (vec![1], vec![1], vec![0], vec![0])
        );
        let l = split.resolved(&[2, 3, 5, 7]);
        assert_eq!(
            (l.ingest, l.extractor, l.extractor_workers.clone(), l.mapper),
            (vec![7], vec![7], vec![2, 3, 5], vec![2, 3, 5])
        );
        assert_eq!(split.resolved(&[0]), CpuLayout::default(), "one CPU: nothing to split");
        let lists = CpuConfig { mapper: vec![3], ..CpuConfig::default() };
        assert_eq!(lists.resolved(&[0, 1]).mapper, vec![3], "the lists as given");
        assert_eq!(
            CpuConfig::default().resolved(&[0, 1]),
            CpuLayout::default(),
            "no layout unless asked"
        );
    }
}
