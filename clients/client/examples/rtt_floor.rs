//! The floor under a `query_seq` round trip: the same iceoryx2 config, services, ports and
//! waits as the mapper and dejavu-client, and no map (scripts/bench-python-client.sh prints it
//! beside the real mapper's round trip).
//!
//! ```sh
//! # client and bare server, each round trip split into its hops
//! rtt_floor CONFIG COUNT [--client lib|spin] [--server waitset|spin] [--stats] [--work-us N]
//! # the bare server alone on CONFIG's own prefix, until SIGINT/SIGTERM (for the Python client)
//! rtt_floor --serve CONFIG [--server waitset|spin] [--stats] [--work-us N]
//! # one byte there and back over two pipes between two processes: the machine's wake-up floor
//! rtt_floor --pipe COUNT
//! ```
//!
//! `rtt_floor CONFIG COUNT` starts itself again as the server on a prefix of its own
//! (`rtt-floor-<pid>`) with CONFIG's `[system]` and `[transport]` (the iceoryx2 config and the
//! services' settings of dejavu-protocol `Ports`), so no pipeline need be running. The server
//! loops as the mapper does: it answers every waiting request with five matches and notifies
//! `map/updates` after each, then sleeps in an iceoryx2 WaitSet on `map/query_ready`
//! (`--server spin` polls instead, one CPU kept busy). `--stats` adds to every reply what the
//! mapper adds to a Stats query's answer only: `StageHistograms::summaries()` over histograms
//! holding a Corridor run's stages (their cost, and the Python client's to decode them);
//! `--work-us N` keeps the server's CPU busy for N µs per request, a stand-in for the search.
//! `--client lib` (the default) queries through `dejavu_client::Client::query_seq`, which sleeps
//! on `map/updates`; `--client spin` polls the pending response instead. The request's `seq`
//! carries the client's send stamp and the first two matches the server's receipt and answer
//! stamps (`now_ns`, CLOCK_MONOTONIC), so each round trip splits into the request hop (send to
//! the server's receipt: the server's wake-up), the service, and the response hop (answer to the
//! client's receipt: the client's wake-up). Each side's CPU time per query is its thread's
//! (`/proc/thread-self/schedstat`).

mod support;

use std::io::{Read, Write};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dejavu_client::{Client, Endpoint, Match, ResponseHeader};
use dejavu_protocol::{Ports, QueryHeader, QueryKind, now_ns, update_event};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use support::{corridor_histograms, percentiles};

type Error = Box<dyn std::error::Error>;

/// The request seq that stops the server.
const STOP: u64 = u64::MAX;

fn main() -> Result<(), Error> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("--serve") => serve(&args[1..]),
        Some("--pipe") => pipe(count(args.get(1))?),
        Some("--pipe-echo") => pipe_echo(),
        Some(config) if !config.starts_with("--") => client(config, &args[1..]),
        _ => Err(usage().into()),
    }
}

fn usage() -> &'static str {
    "usage: rtt_floor CONFIG COUNT [--client lib|spin] [--server waitset|spin] [--stats] \
     [--work-us N] | --serve CONFIG [--server waitset|spin] [--stats] [--work-us N] \
     | --pipe COUNT"
}

fn count(arg: Option<&String>) -> Result<usize, Error> {
    let s = arg.ok_or(usage())?;
    let n: usize = s.parse().map_err(|e| format!("COUNT '{s}': {e}"))?;
    if n == 0 {
        return Err("COUNT must be at least 1".into());
    }
    Ok(n)
}

/// CPU time of the calling thread so far, ns (/proc/thread-self/schedstat); 0 where unreadable.
fn thread_cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(0)
}

/// The endpoint of CONFIG on a prefix of this run's own.
fn endpoint(config: &str, prefix: &str) -> Result<Endpoint, Error> {
    let mut e = Endpoint::load(&PathBuf::from(config))?;
    e.prefix = prefix.to_owned();
    Ok(e)
}

fn client(config: &str, opts: &[String]) -> Result<(), Error> {
    let n = count(opts.first())?;
    let (mut spin_client, mut spin_server, mut stats) = (false, false, false);
    let mut work_us = String::from("0");
    let mut it = opts[1..].iter();
    while let Some(o) = it.next() {
        match (o.as_str(), it.clone().next().map(String::as_str)) {
            ("--client", Some(v @ ("lib" | "spin"))) => {
                spin_client = v == "spin";
                it.next();
            }
            ("--server", Some(v @ ("waitset" | "spin"))) => {
                spin_server = v == "spin";
                it.next();
            }
            ("--stats", _) => stats = true,
            ("--work-us", Some(v)) => {
                work_us = v.to_owned();
                it.next();
            }
            _ => return Err(format!("unknown option '{o}': {}", usage()).into()),
        }
    }
    let prefix = format!("rtt-floor-{}", std::process::id());
    let ep = endpoint(config, &prefix)?;
    let mut server = Command::new(std::env::current_exe()?)
        .args(["--serve", config, "--prefix", &prefix, "--server"])
        .arg(if spin_server { "spin" } else { "waitset" })
        .args(stats.then_some("--stats"))
        .args(["--work-us", &work_us])
        .stdout(Stdio::piped())
        .spawn()?;
    let out = measure(&ep, n, spin_client);
    // stop the server whatever happened, then report
    let stopped = Client::connect_queries(&ep, &format!("{prefix}-stop"))
        .and_then(|c| c.query_seq(STOP, 5, Duration::from_secs(5)));
    let mut server_out = String::new();
    if let Some(mut s) = server.stdout.take() {
        s.read_to_string(&mut server_out)?;
    }
    let status = server.wait()?;
    let (mut rtt, mut req, mut svc, mut resp, cpu) = out?;
    stopped?;
    if !status.success() {
        return Err(format!("the server exited with {status}").into());
    }
    println!(
        "floor: bare server ({}{}{}), client {}: round trip over {n} queries: {}; client CPU {:.0} us per query",
        if spin_server { "polling" } else { "WaitSet, as the mapper" },
        if stats { ", with the mapper's stage summaries" } else { "" },
        if work_us == "0" { String::new() } else { format!(", {work_us} us of work per query") },
        if spin_client { "polling" } else { "dejavu_client (sleeps on map/updates)" },
        percentiles(&mut rtt),
        cpu as f64 / n as f64 / 1e3
    );
    println!("  request hop (send -> server receipt): {}", percentiles(&mut req));
    println!("  server (receipt -> answer sent):      {}", percentiles(&mut svc));
    println!("  response hop (answer -> receipt):     {}", percentiles(&mut resp));
    print!("{server_out}");
    Ok(())
}

type Samples = (Vec<u64>, Vec<u64>, Vec<u64>, Vec<u64>, u64);

/// `n` round trips after 100 warm-up ones: total, request hop, service, response hop (ns) and
/// the client thread's CPU time over the measured ones.
fn measure(ep: &Endpoint, n: usize, spin: bool) -> Result<Samples, Error> {
    let client = Client::connect_queries(ep, &format!("{}-client", ep.prefix))?;
    let timeout = Duration::from_secs(5);
    // the server is up once it answers
    let t0 = Instant::now();
    while client.query_seq(now_ns(), 5, Duration::from_millis(200)).is_err() {
        if t0.elapsed() > Duration::from_secs(10) {
            return Err("the floor server did not answer within 10 s".into());
        }
    }
    let ports = Ports::new(ep, &format!("{}-raw", ep.prefix))?;
    let raw = ports.query_client()?;
    let ready = ports.notifier(&ports.names.query_ready())?;
    let one = |sent: u64| -> Result<Vec<Match>, Error> {
        if !spin {
            return Ok(client.query_seq(sent, 5, timeout)?.matches);
        }
        let mut req = raw.loan_slice_uninit(0).map_err(|e| format!("loan: {e:?}"))?;
        *req.user_header_mut() = QueryHeader::new(QueryKind::BySeq, sent, 5, 0);
        let pending = req.write_from_fn(|_| 0.0).send().map_err(|e| format!("send: {e:?}"))?;
        ready.notify().map_err(|e| format!("notify: {e:?}"))?;
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(r) = pending.receive().map_err(|e| format!("receive: {e:?}"))? {
                let h: ResponseHeader = *r.user_header();
                h.check_version()?;
                return Ok(r.payload().to_vec());
            }
            if Instant::now() > deadline {
                return Err("no answer within 5 s".into());
            }
            std::hint::spin_loop();
        }
    };
    for _ in 0..100 {
        one(now_ns())?;
    }
    let (mut rtt, mut req, mut svc, mut resp) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    let cpu0 = thread_cpu_ns();
    for _ in 0..n {
        let sent = now_ns();
        let m = one(sent)?;
        let got = now_ns();
        let [received, answered] = [m.first(), m.get(1)].map(|m| m.map_or(0, |m| m.stamp_ns));
        rtt.push(got - sent);
        req.push(received.saturating_sub(sent));
        svc.push(answered.saturating_sub(received));
        resp.push(got.saturating_sub(answered));
    }
    Ok((rtt, req, svc, resp, thread_cpu_ns() - cpu0))
}

/// The server: `--serve CONFIG [--prefix PREFIX] [--server waitset|spin] [--stats]`; stops at a
/// request for seq [`STOP`] or at SIGINT/SIGTERM, then prints its own figures.
fn serve(args: &[String]) -> Result<(), Error> {
    let config = args.first().ok_or(usage())?;
    let (mut prefix, mut spin, mut stats, mut work_us) = (None, false, false, 0u64);
    let mut it = args[1..].iter();
    while let Some(o) = it.next() {
        match (o.as_str(), it.clone().next()) {
            ("--prefix", Some(p)) => {
                prefix = Some(p.clone());
                it.next();
            }
            ("--server", Some(v)) if v == "waitset" || v == "spin" => {
                spin = v == "spin";
                it.next();
            }
            ("--stats", _) => stats = true,
            ("--work-us", Some(v)) => {
                work_us = v.parse().map_err(|e| format!("--work-us '{v}': {e}"))?;
                it.next();
            }
            _ => return Err(format!("unknown option '{o}': {}", usage()).into()),
        }
    }
    let hist = stats.then(|| corridor_histograms(0));
    let ep = match prefix {
        Some(p) => endpoint(config, &p)?,
        None => Endpoint::load(&PathBuf::from(config))?,
    };
    let prefix = ep.prefix.clone();
    let ports = Ports::new(&ep, &format!("{prefix}-server"))?;
    let server = ports.query_server(16)?;
    let query_ready = ports.listener(&ports.names.query_ready())?;
    let updates = ports.notifier(&ports.names.map_updates())?;
    let ws = ports.waitset()?;
    let _guard = ws.attach_notification(&query_ready).map_err(|e| format!("attach: {e:?}"))?;
    let mut served: Vec<u64> = Vec::new();
    let cpu0 = thread_cpu_ns();
    'outer: loop {
        while let Some(req) = server.receive().map_err(|e| format!("receive: {e:?}"))? {
            let received = now_ns();
            // the search's stand-in: the CPU busy for --work-us
            while now_ns() < received + work_us * 1000 {
                std::hint::spin_loop();
            }
            let q: QueryHeader = *req.user_header();
            let mut header = ResponseHeader::ok();
            if let Some(h) = &hist {
                let stages = h.summaries();
                header.stage_count = stages.len().min(header.stages.len()) as u32;
                for (slot, s) in header.stages.iter_mut().zip(stages) {
                    *slot = s.into();
                }
            }
            let mut resp = req.loan_slice_uninit(5).map_err(|e| format!("loan: {e:?}"))?;
            *resp.user_header_mut() = header;
            let answered = now_ns();
            let resp = resp.write_from_fn(|i| Match {
                seq: i as u64,
                stamp_ns: [received, answered].get(i).copied().unwrap_or(0),
                distance: 0.0,
                _pad: 0,
            });
            resp.send().map_err(|e| format!("send: {e:?}"))?;
            updates
                .notify_with_custom_event_id(EventId::new(update_event::RESPONSE))
                .map_err(|e| format!("notify: {e:?}"))?;
            served.push(now_ns() - received);
            if q.seq == STOP {
                break 'outer;
            }
        }
        if spin {
            // a termination request (SIGINT/SIGTERM) ends the loop as the WaitSet's would
            if ports.node.wait(Duration::ZERO).is_err() {
                break;
            }
            std::hint::spin_loop();
            continue;
        }
        let r = ws
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Continue,
                Duration::from_secs(1),
            )
            .map_err(|e| format!("waitset: {e:?}"))?;
        let _ = query_ready.try_wait(|_| {});
        if r == WaitSetRunResult::TerminationRequest {
            break;
        }
    }
    let cpu = thread_cpu_ns() - cpu0;
    let n = served.len();
    if n == 0 {
        return Ok(());
    }
    println!(
        "  server CPU {:.0} us per query; receipt -> answered and notified: {}",
        cpu as f64 / n as f64 / 1e3,
        percentiles(&mut served)
    );
    Ok(())
}

/// One byte there and back over two pipes to a child process, `n` times.
fn pipe(n: usize) -> Result<(), Error> {
    let mut child = Command::new(std::env::current_exe()?)
        .arg("--pipe-echo")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()?;
    let (Some(mut to), Some(mut from)) = (child.stdin.take(), child.stdout.take()) else {
        return Err("no pipes to the echo child".into());
    };
    let mut b = [0u8; 1];
    let mut ns = Vec::with_capacity(n);
    for i in 0..n + 100 {
        let t = now_ns();
        to.write_all(&[1])?;
        from.read_exact(&mut b)?;
        if i >= 100 {
            ns.push(now_ns() - t);
        }
    }
    drop(to);
    child.wait()?;
    println!("pipe ping-pong between two processes, {n} round trips: {}", percentiles(&mut ns));
    Ok(())
}

fn pipe_echo() -> Result<(), Error> {
    let (mut i, mut o) = (std::io::stdin().lock(), std::io::stdout().lock());
    let mut b = [0u8; 1];
    while i.read_exact(&mut b).is_ok() {
        o.write_all(&b)?;
        o.flush()?;
    }
    Ok(())
}
