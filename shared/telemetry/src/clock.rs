//! One monotonic clock for every process on the machine, and the arithmetic of its stamps.

/// Nanoseconds of `CLOCK_MONOTONIC`: one clock for every process on the machine (stamps taken
/// in the ingest process and read in the mapper compare directly). Not related to wall time.
pub fn now_ns() -> u64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    let secs = u64::try_from(t.tv_sec).unwrap_or(0);
    let nanos = u64::try_from(t.tv_nsec).unwrap_or(0);
    secs.saturating_mul(1_000_000_000).saturating_add(nanos)
}

/// Nanoseconds from stamp `from` to stamp `to` (both from [`now_ns`]), 0 if `to` is earlier.
pub fn elapsed_ns(from: u64, to: u64) -> u64 {
    to.saturating_sub(from)
}

/// Splits a frame's publish → receive interval at the moment the receiver became idle (done
/// with its previous frame): `(queue wait, transport)` with queue wait = `max(0, idle − sent)`
/// and transport = `received − max(sent, idle)`. A frame sent while the receiver was idle has
/// no queue wait and its transport includes the event wake-up; a frame that had to wait has its
/// waiting time counted as queue wait only. The two add up to `received − sent` (when the
/// stamps are ordered), so nothing is hidden or counted twice.
pub fn split_transport(sent_ns: u64, idle_ns: u64, received_ns: u64) -> (u64, u64) {
    let start = sent_ns.max(idle_ns);
    (elapsed_ns(sent_ns, start), elapsed_ns(start, received_ns))
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    #[test]
    fn transport_is_split_at_the_idle_stamp() {
        // extractor idle before the frame was sent: all transport (wake-up), no wait
        assert_eq!(split_transport(1_000, 400, 1_050), (0, 50));
        // frame sent while the extractor was busy until 9_000: the wait is queue wait
        assert_eq!(split_transport(1_000, 9_000, 9_004), (8_000, 4));
        let (w, t) = split_transport(1_000, 9_000, 9_004);
        assert_eq!(w + t, 8_004);
        // unordered stamps never underflow
        assert_eq!(split_transport(1_000, 0, 900), (0, 0));
    }

    #[test]
    fn monotonic_clock_advances() {
        let a = now_ns();
        std::thread::sleep(Duration::from_millis(2));
        let b = now_ns();
        assert!(b > a);
        assert!(elapsed_ns(a, b) >= 2_000_000);
        assert_eq!(elapsed_ns(b, a), 0);
    }

    /// Spawns this test binary to run this same test as a child (`DEJAVU_TELEMETRY_CLOCK_CHILD`
    /// set), which prints one stamp; the child's stamp falls between the parent's two.
    #[test]
    fn clock_is_shared_across_processes() {
        if std::env::var_os("DEJAVU_TELEMETRY_CLOCK_CHILD").is_some() {
            println!("STAMP={}", now_ns());
            return;
        }
        let exe = std::env::current_exe().expect("test binary path");
        let before = now_ns();
        let out = std::process::Command::new(exe)
            .args(["--exact", "clock::tests::clock_is_shared_across_processes", "--nocapture"])
            .args(["--test-threads=1"])
            .env("DEJAVU_TELEMETRY_CLOCK_CHILD", "1")
            .output()
            .expect("run child");
        let after = now_ns();
        let text = String::from_utf8_lossy(&out.stdout);
        let stamp: u64 = text
            .split("STAMP=")
            .nth(1)
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("child printed no stamp: {text}"));
        assert!(before <= stamp && stamp <= after, "{before} <= {stamp} <= {after}");
    }
}
