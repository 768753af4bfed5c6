//! The real processes end to end: closures received by a client equal the offline matcher's,
//! and again when the run is repeated over its map (every frame a stored duplicate, tested
//! again); a mapper killed with SIGKILL is restarted, keeps every acknowledged frame exactly
//! once and publishes every closure at least once; an ingest killed with SIGKILL is restarted
//! and resumes after the last acknowledged frame; the `[cpu]` layout places each thread;
//! `dejavu profile` writes the stage table per backend.

use std::collections::BTreeSet;

use dejavu_client::Options;
use dejavu_tests::{Followed, TestPipeline, find_processes, follow, repo_root, signal};

/// Offline: descriptors from dejavu-engine for every image, then the loop rule with dejavu-index.
fn offline_closures(p: &TestPipeline) -> Vec<(u64, u64, f32)> {
    let cfg = p.load_config();
    let rows = dejavu_tests::offline_descriptors(p);
    let Some(dim) = rows.first().map(Vec::len) else { panic!("no descriptor") };
    let all = rows.concat();
    let m =
        dejavu_index::MatRef::new(&all, rows.len(), dim).expect("the descriptors form a matrix");
    let nn = dejavu_index::knn_single_run(m, 1, cfg.mapper.exclude_window as usize)
        .expect("the exact nearest neighbours");
    let Some(threshold) = cfg.mapper.threshold else { panic!("the single-frame rule's threshold") };
    nn.iter()
        .enumerate()
        .filter_map(|(q, l)| {
            l.first()
                .filter(|n| n.distance <= threshold)
                .map(|n| (q as u64, n.index as u64, n.distance))
        })
        .collect()
}

#[test]
fn closures_received_equal_the_offline_matcher() {
    let p = TestPipeline::new("closures", "", 0.68, 30);
    let client = p.connect(Options::ALL);
    let Followed { seen, stdout: summary, .. } = follow(&client, &mut p.up_command(), |_| {});
    let closures = &seen.decisions;
    assert_eq!(seen.stored().len(), 222, "every frame acknowledged once\n{summary}");
    let offline = offline_closures(&p);
    assert!(!offline.is_empty(), "the offline matcher finds closures at this threshold");
    let got: Vec<(u64, u64)> = closures.iter().map(|c| (c.query_seq, c.match_seq)).collect();
    let want: Vec<(u64, u64)> = offline.iter().map(|&(q, r, _)| (q, r)).collect();
    assert_eq!(got, want, "same closures (query, match) as offline");
    for (c, &(_, _, d)) in closures.iter().zip(&offline) {
        assert!(
            (c.distance - d).abs() <= 1e-5,
            "seq {}: distance {} online vs {} offline",
            c.query_seq,
            c.distance,
            d
        );
    }
    assert!(
        summary.contains("end-to-end")
            && summary.contains("| queue wait |")
            && summary.contains("| transport |"),
        "summary has the stage table:\n{summary}"
    );

    // Again over the same map: every frame comes as one the map already holds, the state a
    // restarted mapper is in for frames replayed after a crash between storing and loop-testing
    // them. Each is acknowledged as a duplicate, not stored twice, and tested again: the same
    // closures, at the same distances.
    let again = follow(&client, &mut p.up_command(), |_| {});
    let (stored, summary) = (again.seen.stored(), &again.stdout);
    assert!(stored.is_empty(), "nothing stored anew: {stored:?}\n{summary}");
    assert_eq!(
        again.seen.duplicates(),
        222,
        "every frame acknowledged as already stored\n{summary}"
    );
    let got_again: Vec<(u64, u64)> =
        again.seen.decisions.iter().map(|c| (c.query_seq, c.match_seq)).collect();
    assert_eq!(got_again, want, "the second run over the map closes the same loops\n{summary}");
    for (c, &(_, _, d)) in again.seen.decisions.iter().zip(&offline) {
        assert!(
            (c.distance - d).abs() <= 1e-5,
            "second run, seq {}: distance {} vs {} offline",
            c.query_seq,
            c.distance,
            d
        );
    }
    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    assert_eq!(map.records().count(), 222, "the map still holds each frame once ({report})");
    drop(client);
    p.cleanup();
}

#[test]
fn killed_mapper_is_restarted_and_keeps_every_acknowledged_frame() {
    let p = TestPipeline::new("fault", "", 0.68, 30);
    let client = p.connect(Options::ALL);
    let mut killed = false;
    let mut acked_before = BTreeSet::new();
    let Followed { stdout: summary, seen, .. } = follow(&client, &mut p.up_command(), |seen| {
        let acked = seen.stored();
        if !killed && acked.len() >= 60 {
            let run_dir = format!("pipeline-{}/run-", p.prefix);
            let pids = find_processes(&["dejavu-mapper", &run_dir]);
            assert_eq!(pids.len(), 1, "one mapper of this run: {pids:?}");
            acked_before = acked;
            signal(pids[0], libc::SIGKILL);
            killed = true;
        }
    });
    let closures = seen.decisions;
    assert!(killed, "the run ended before 60 frames were acknowledged");
    assert!(
        summary.contains("mapper: restarted 1 time(s)"),
        "supervisor restarted the mapper:\n{summary}"
    );
    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let seqs: Vec<u64> = map.records().map(|r| r.seq).collect();
    let unique: BTreeSet<u64> = seqs.iter().copied().collect();
    assert_eq!(unique.len(), seqs.len(), "no duplicate records ({report})");
    for s in &acked_before {
        assert!(
            unique.contains(s),
            "seq {s} was acknowledged before the kill but is not in the map"
        );
    }
    // Closures at least once: frames stored but not yet loop-tested when the mapper died are
    // tested by the restarted one (replayed from the history), so none is lost; a closure may
    // come twice, never a wrong one.
    let got: BTreeSet<(u64, u64)> = closures.iter().map(|c| (c.query_seq, c.match_seq)).collect();
    let want: BTreeSet<(u64, u64)> = offline_closures(&p).iter().map(|&(q, r, _)| (q, r)).collect();
    assert_eq!(
        got, want,
        "every offline closure received (at least once) across the restart, and no other"
    );
    drop(client);
    p.cleanup();
}

#[test]
fn killed_ingest_resumes_after_the_last_acknowledged_frame() {
    let p = TestPipeline::new("ingest-kill", "", 0.68, 30);
    let cfg = p.load_config();
    let client = p.connect(Options::ALL);
    let mut killed_at = None;
    let f = follow(&client, &mut p.up_command(), |seen| {
        let acked = seen.stored();
        if killed_at.is_none() && acked.len() >= 60 {
            let run_dir = format!("pipeline-{}/run-", p.prefix);
            let pids = find_processes(&["dejavu-ingest", &run_dir]);
            assert_eq!(pids.len(), 1, "one ingest of this run: {pids:?}");
            signal(pids[0], libc::SIGKILL);
            killed_at = Some(acked.len());
        }
    });
    let Some(killed_at) = killed_at else {
        panic!("the run ended before 60 frames were acknowledged")
    };
    assert!(
        f.stdout.contains("ingest: restarted 1 time(s)"),
        "supervisor restarted ingest:\n{}",
        f.stdout
    );
    assert!(f.stderr.contains("resuming after seq"), "the restarted ingest resumed:\n{}", f.stderr);
    // every frame of the sequence stored exactly once
    assert_eq!(
        f.seen.stored(),
        (0..222).collect::<BTreeSet<u64>>(),
        "every seq acknowledged as stored once"
    );
    let (map, report) = dejavu_index::MapFile::load(&p.map_file).expect("the map file loads");
    let seqs: Vec<u64> = map.records().map(|r| r.seq).collect();
    assert_eq!(
        seqs,
        (0..222).collect::<Vec<u64>>(),
        "the map holds each seq once, in order ({report})"
    );
    // a restart from frame 0 would send the >= 60 acknowledged frames again; resuming re-sends at
    // most what was in flight (ingest credit, frame queue, extractor, mapper) when ingest died
    let in_flight = (cfg.source.in_flight as usize + cfg.transport.frame_buffer + 2) as u64;
    assert!(
        f.seen.duplicates() as u64 <= in_flight,
        "{} frames sent twice after the restart (killed after {killed_at} acks); at most {in_flight} were in flight",
        f.seen.duplicates()
    );
    drop(client);
    p.cleanup();
}

#[test]
fn the_cpu_layout_places_each_services_threads() {
    // The shipped configs' layout: with 2+ CPUs, ingest and the extractor's receiving thread on
    // the last CPU, the rest on the others; with one, everything where it was.
    let p = TestPipeline::new("cpu", "[cpu]\nsplit = true\nextractor_slice_us = 100", 0.68, 30);
    let cfg = p.load_config();
    let allowed = dejavu_sched::current_affinity().expect("this thread's CPU affinity reads");
    let layout = cfg.cpu.resolved(&allowed);
    let or_all = |l: &Vec<usize>| if l.is_empty() { allowed.clone() } else { l.clone() };
    let (receiver, others) = (or_all(&layout.extractor), or_all(&layout.mapper));
    if allowed.len() >= 2 {
        assert_ne!(receiver, others, "split gives the receiver a CPU of its own: {layout:?}");
    }
    let client = p.connect(Options::ALL);
    let run_dir = format!("pipeline-{}/run-", p.prefix);
    let mut checked = Vec::new();
    let f = follow(&client, &mut p.up_command(), |seen| {
        if !checked.is_empty() || seen.stored().len() < 20 {
            return;
        }
        for service in ["dejavu-ingest", "dejavu-extractor", "dejavu-mapper"] {
            let pids = find_processes(&[service, &run_dir]);
            assert_eq!(pids.len(), 1, "one {service} of this run: {pids:?}");
            let pid = pids[0];
            let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
                panic!("{service}: no /proc/{pid}/task")
            };
            for t in tasks.flatten() {
                let Some(tid) = t.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) else {
                    continue;
                };
                let want = match service {
                    "dejavu-ingest" => &receiver,
                    "dejavu-extractor" if tid == pid => &receiver,
                    _ => &others,
                };
                let got = dejavu_sched::thread_affinity(tid)
                    .unwrap_or_else(|e| panic!("{service} thread {tid}: {e}"));
                assert_eq!(&got, want, "{service} thread {tid} (main: {})", tid == pid);
                checked.push((service, tid));
            }
        }
    });
    assert!(checked.len() >= 4, "threads checked mid-run: {checked:?}\n{}", f.stdout);
    assert_eq!(f.seen.stored().len(), 222, "every frame stored\n{}", f.stdout);
    assert!(
        [
            "scheduler slice of the frame-receiving thread",
            "this kernel keeps its own slice",
            "going on with the kernel's slice"
        ]
        .iter()
        .any(|m| f.stderr.contains(m)),
        "the extractor says what became of its slice:\n{}",
        f.stderr
    );
    drop(client);
    p.cleanup();
}

#[test]
fn profile_writes_the_stage_table_per_backend() {
    let p = TestPipeline::new("profile", "[cpu]\nsplit = true", 0.68, 30);
    let out = p.dir.path().join("reports/latency.md");
    let profile = |backends: &str| {
        std::process::Command::new(dejavu_tests::bin_dir().join("dejavu"))
            .args(["profile", "--config"])
            .arg(&p.config)
            .arg("--out")
            .arg(&out)
            .args(["--backends", backends, "--max-frames", "40"])
            .env("DEJAVU_MODELS", repo_root().join("models"))
            .output()
            .expect("dejavu profile starts")
    };
    // an unknown backend is refused before anything runs, naming the allowed ones
    let refused = profile("cpu,nonesuch");
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success(), "--backends nonesuch is accepted:\n{stderr}");
    assert!(
        stderr.contains("nonesuch") && stderr.contains("cpu, gpu, auto, software"),
        "the refusal names the value and the allowed ones:\n{stderr}"
    );
    assert!(!out.exists(), "a refused profile writes no report");
    // a backend whose device is missing (a hardware GPU, on most test machines) gets a column
    // saying why; one whose device is present is measured
    let run = profile("cpu,gpu");
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "dejavu profile failed: {}\n{stderr}", run.status);
    let md = std::fs::read_to_string(&out).unwrap_or_else(|e| panic!("{}: {e}", out.display()));
    assert!(
        md.contains("| stage | cpu p50 | cpu p99 | gpu p50 | gpu p99 |"),
        "one column pair per backend:\n{md}"
    );
    let gpu_missing = md.contains("- gpu: **missing**: ");
    for stage in ["decode", "transport", "CNN forward", "search", "end-to-end"] {
        let Some(row) = md.lines().find(|l| l.starts_with(&format!("| {stage} |"))) else {
            panic!("no {stage} row:\n{md}")
        };
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        // | stage | cpu p50 | cpu p99 | gpu p50 | gpu p99 |
        let measured =
            |c: &&str| c.ends_with('s') && c.chars().next().is_some_and(|d| d.is_ascii_digit());
        assert!(cells.get(2).is_some_and(measured), "{stage}: a measured cpu p50: {row}");
        if gpu_missing {
            assert_eq!(cells.get(4).copied(), Some("missing"), "{stage}: gpu is missing: {row}");
        } else {
            assert!(cells.get(4).is_some_and(measured), "{stage}: a measured gpu p50: {row}");
        }
    }
    assert!(md.contains("CPU layout: ingest "), "the report says where the threads ran:\n{md}");
    assert!(md.contains("frames in map: 40"), "the cpu run's summary, 40 frames:\n{md}");
    p.cleanup();
}
