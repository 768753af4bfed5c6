//! Kill safety of the map file, in a test binary of its own: the test re-runs itself as a child
//! process, and a fork in a process whose other test threads hold map files would briefly share
//! their `flock`ed descriptors with the child, making those tests see `Locked` at random.

mod common;

use std::io::Write;

use common::{desc, spec};
use dejavu_index::{DurableMap, FlushPolicy, MapFile};

/// Kill safety: a child process appends records (acknowledging each on stdout) and is
/// SIGKILLed mid-stream; every acknowledged record is in the reopened file, with no duplicate.
#[test]
fn kill_safety_acknowledged_records_survive_sigkill() {
    if let Ok(path) = std::env::var("DEJAVU_INDEX_KILL_CHILD") {
        // Child: append forever, acknowledging each insert.
        let (mut m, _) =
            DurableMap::open(&path, &spec(64), FlushPolicy::Never).expect("child open");
        let mut out = std::io::stdout();
        let start = m.map().seq_range().map_or(0, |(_, last)| last + 1);
        for s in start.. {
            m.insert(s, s, &desc(s, 64)).expect("child insert");
            writeln!(out, "ACK {s}").expect("ack");
            out.flush().expect("flush");
        }
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("map.djv");
    let exe = std::env::current_exe().expect("exe");
    for round in 0..3 {
        let mut child = std::process::Command::new(&exe)
            .args([
                "--exact",
                "kill_safety_acknowledged_records_survive_sigkill",
                "--nocapture",
                "--test-threads=1",
            ])
            .env("DEJAVU_INDEX_KILL_CHILD", &path)
            .stdout(std::process::Stdio::piped())
            .spawn()
            .expect("spawn");
        let stdout = child.stdout.take().expect("stdout");
        let mut last_ack = None;
        use std::io::BufRead;
        for line in std::io::BufReader::new(stdout).lines() {
            let line = line.expect("line");
            if let Some(s) = line.strip_prefix("ACK ") {
                last_ack = Some(s.trim().parse::<u64>().expect("seq"));
                if last_ack >= Some(200 * (round + 1)) {
                    child.kill().expect("kill");
                    break;
                }
            }
        }
        let _ = child.wait();
        let last_ack = last_ack.expect("child acknowledged something");
        let (map, _report) = MapFile::load(&path).expect("reload after kill");
        let seqs: Vec<u64> = map.records().map(|r| r.seq).collect();
        assert!(
            seqs.len() as u64 > last_ack,
            "round {round}: ack {last_ack} but {} records",
            seqs.len()
        );
        assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "round {round}: seqs not dense/unique");
        for r in map.records() {
            assert_eq!(r.descriptor, desc(r.seq, 64).as_slice());
        }
    }
}
