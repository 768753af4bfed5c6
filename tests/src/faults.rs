//! A fault put into a running pipeline: one service signalled mid-run, then the map checked
//! for every seq exactly once (tests/tests/faults.rs, and the live sources' tests).

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use dejavu_client::Client;
use dejavu_protocol::{ACK_DUPLICATE, ACK_NOT_STORED};

use crate::process::Running;
use crate::{TestPipeline, signal};

/// Corridor's frames (reference and query runs).
pub const FRAMES: u64 = 222;

/// Runs pipeline `p` (Corridor's [`FRAMES`] frames, from any source, ingest at `fps` for the
/// messages), sends `sig` to `service` once `at` frames are acknowledged as stored (not as
/// duplicates, nor as not stored: keyframes, docs/algorithms/keyframes.md), and checks
/// that `dejavu up` ends well with every seq in the map exactly once and no seq acknowledged as
/// stored twice.
pub fn signal_in(p: &TestPipeline, service: &str, fps: u32, at: usize, sig: i32) {
    let cfg = p.load_config();
    let client = Client::connect(&cfg.endpoint(), &format!("{}-test-client", p.prefix))
        .expect("connect a test client to the pipeline");
    let mut up = Running::start(p);
    let mut stored = Vec::new();
    let mut duplicates = 0u64;
    let mut killed = None;
    let t = Instant::now();
    let status = loop {
        let _ = client.wait(Duration::from_millis(100));
        for a in client.acks().unwrap_or_default() {
            if a.is_end_of_stream() || a.is_control() {
                continue;
            }
            if a.flags & (ACK_DUPLICATE | ACK_NOT_STORED) == 0 {
                stored.push(a.seq);
            } else {
                duplicates += 1;
            }
        }
        if killed.is_none() && stored.len() >= at {
            let pid = up.service(service);
            signal(pid, sig);
            killed = Some((pid, stored.len()));
        }
        if let Some(st) = up.exited() {
            break st;
        }
        if t.elapsed() > Duration::from_secs(400) {
            up.give_up(&format!("{service} fps {fps}: dejavu up did not finish"));
        }
    };
    std::thread::sleep(Duration::from_millis(200));
    let (out, err) = (up.stdout(), up.stderr());
    assert!(status.success(), "{service} fps {fps}: dejavu up failed: {status}\n{out}\n{err}");
    let Some((pid, at)) = killed else {
        panic!("{service} fps {fps}: ended before {at} acks\n{err}")
    };
    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let seqs: Vec<u64> = map.records().map(|r| r.seq).collect();
    assert_eq!(
        seqs,
        (0..FRAMES).collect::<Vec<u64>>(),
        "{service} (pid {pid}) killed after {at} acks at fps {fps}: the map holds every seq once, \
         in order ({report})\n{err}"
    );
    let unique: BTreeSet<u64> = stored.iter().copied().collect();
    assert_eq!(
        unique.len(),
        stored.len(),
        "{service} fps {fps}: a seq acknowledged as stored twice"
    );
    eprintln!(
        "{service} fps {fps}: killed after {at} acks; {} stored acks seen, {duplicates} duplicates",
        stored.len()
    );
    drop(client);
}
