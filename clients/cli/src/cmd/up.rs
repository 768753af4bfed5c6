//! `dejavu up --config FILE`: starts ingest, extractor and mapper as separate OS processes
//! (binaries beside the `dejavu` executable), supervises them and prints a summary.
//!
//! Start: resources of dead iceoryx2 nodes are removed; the mapper starts first (answers a stats
//! query when ready), then the extractor (ready when it announces itself on `frames/done`), then
//! ingest. A service that crashes is restarted after a backoff that doubles per consecutive
//! crash (`system.restart_backoff_ms` .. `restart_backoff_max_ms`, at most
//! `system.max_restarts` times); a restarted ingest resumes after the last frame the mapper
//! acknowledged (`dejavu-ingest --resume-after SEQ`), not at frame 0. Ctrl-C / SIGTERM stops every service (SIGTERM, then SIGKILL
//! after 5 s). A finite source ends the run: ingest exits, the extractor drains and exits, the
//! mapper acknowledges end of stream, the summary is printed and the mapper is stopped.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use dejavu_client::{Client, LoopClosure, Reply};
use dejavu_protocol::Config;
use signal_hook::consts::{SIGCHLD, SIGINT, SIGTERM};

#[derive(clap::Args)]
pub struct Args {
    /// Pipeline configuration (TOML), e.g. configs/default.toml.
    #[arg(long)]
    pub config: PathBuf,
    /// Print each loop closure as it arrives.
    #[arg(long)]
    pub print_closures: bool,
}

pub fn run(a: Args) -> Result<()> {
    let cfg = Config::load(&a.config)?;
    let s = supervise(cfg, &Options { print_closures: a.print_closures, backend: None })?;
    print!("{}", s.render());
    if s.interrupted {
        eprintln!("stopped by signal");
    }
    Ok(())
}

/// What `supervise` can change beyond the config.
pub struct Options {
    pub print_closures: bool,
    /// Overrides `model.backend`.
    pub backend: Option<String>,
}

/// The end-of-run report.
pub struct Summary {
    pub closures: Vec<LoopClosure>,
    pub stats: Option<Reply>,
    pub restarts: Vec<(String, u32)>,
    pub interrupted: bool,
    pub wall: Duration,
    pub backend: String,
}

impl Summary {
    pub fn render(&self) -> String {
        let mut o = String::new();
        use std::fmt::Write as _;
        let _ = writeln!(o, "\n== dejavu run summary ({} backend) ==", self.backend);
        if let Some(r) = &self.stats {
            let st = &r.stats;
            let _ = writeln!(
                o,
                "frames in map: {} (received this run: {}, rejected: {}), closures: {}, model {} layer {} dim {}",
                st.frames,
                st.received,
                st.rejected,
                self.closures.len(),
                st.model,
                st.layer,
                st.dim
            );
            let _ = writeln!(
                o,
                "throughput: {:.2} frames/s (mapper, first to last frame); wall time {:.1} s",
                st.frames_per_s,
                self.wall.as_secs_f64()
            );
            let _ = writeln!(o, "\n{}", dejavu_telemetry::render_table(&r.stages));
        } else {
            let _ = writeln!(
                o,
                "closures: {} (no statistics: the mapper did not answer)",
                self.closures.len()
            );
        }
        for (name, n) in &self.restarts {
            if *n > 0 {
                let _ = writeln!(o, "{name}: restarted {n} time(s)");
            }
        }
        o
    }
}

#[derive(Default)]
struct Watched {
    closures: Vec<LoopClosure>,
    end_of_stream: bool,
    /// Highest seq the mapper acknowledged in this run (stored, or already in the map).
    last_acked: Option<u64>,
}

struct Service {
    name: &'static str,
    exe: PathBuf,
    child: Option<Child>,
    restarts: u32,
    consecutive: u32,
    finished: bool,
}

impl Service {
    fn spawn(&mut self, config: &Path, extra: &[String]) -> Result<()> {
        let child = Command::new(&self.exe)
            .arg("--config")
            .arg(config)
            .args(extra)
            .spawn()
            .with_context(|| format!("start {}", self.exe.display()))?;
        self.child = Some(child);
        Ok(())
    }
    /// `Some(success)` when the process has exited.
    fn poll(&mut self) -> Option<bool> {
        let c = self.child.as_mut()?;
        match c.try_wait() {
            Ok(Some(st)) => {
                self.child = None;
                Some(st.success())
            }
            _ => None,
        }
    }
    fn stop(&mut self) {
        let Some(mut c) = self.child.take() else { return };
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGTERM) };
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(5) {
            if let Ok(Some(_)) = c.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = c.kill();
        let _ = c.wait();
    }
}

/// The service binaries beside the running `dejavu` executable (target/<profile>/).
fn binary(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locate the dejavu executable")?;
    let dir = exe.parent().ok_or_else(|| anyhow!("{} has no folder", exe.display()))?;
    let p = dir.join(name);
    if !p.is_file() {
        bail!(
            "{} not found beside {} (build the services: cargo build --bins)",
            p.display(),
            exe.display()
        );
    }
    Ok(p)
}

/// Runs the pipeline of `cfg` to completion (finite source) or until SIGINT/SIGTERM.
pub fn supervise(mut cfg: Config, opts: &Options) -> Result<Summary> {
    let started = Instant::now();
    if let Some(b) = &opts.backend {
        cfg.model.backend = b.clone();
        cfg.validate()?;
    }
    // A CPU layout this machine cannot give is refused here, before any service starts.
    let layout = cfg.cpu.resolved(&dejavu_sched::current_affinity()?);
    for (key, cpus) in layout.keyed() {
        dejavu_sched::check(key, cpus).with_context(|| format!("config {}", cfg.path.display()))?;
    }
    let ice = dejavu_protocol::ports::iceoryx2_config(&cfg.system.iceoryx2_config)?;
    let (cleaned, failed) = dejavu_protocol::ports::cleanup_dead_nodes(&ice);
    if cleaned + failed > 0 {
        eprintln!(
            "[up] removed resources of {cleaned} dead iceoryx2 node(s) ({failed} could not be removed)"
        );
    }
    // every service reads the same effective config (paths resolved)
    let run_dir = std::env::temp_dir().join(format!("dejavu-up-{}", std::process::id()));
    std::fs::create_dir_all(&run_dir).with_context(|| format!("create {}", run_dir.display()))?;
    let eff = run_dir.join("config.toml");
    std::fs::write(&eff, cfg.to_toml()?).with_context(|| format!("write {}", eff.display()))?;
    if let Some(d) = cfg.mapper.map_file.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("create map folder {}", d.display()))?;
    }

    let stop = Arc::new(AtomicBool::new(false));
    let mut signals = signal_hook::iterator::Signals::new([SIGCHLD, SIGINT, SIGTERM])
        .context("install signal handlers")?;
    let handle = signals.handle();

    // watcher thread: closures and acks from the mapper
    let watched = Arc::new((Mutex::new(Watched::default()), Condvar::new()));
    let w2 = watched.clone();
    let stop2 = stop.clone();
    let print = opts.print_closures;
    let cfg2 = cfg.clone();
    let (tx, rx) = std::sync::mpsc::channel::<Result<(), String>>();
    // iceoryx2 ports are not Send: the watcher connects inside its own thread
    let watcher = std::thread::spawn(move || -> Result<()> {
        let client = match Client::connect_with_signals(
            &cfg2,
            &format!("dejavu-up-{}", std::process::id()),
            false,
        ) {
            Ok(c) => {
                let _ = tx.send(Ok(()));
                c
            }
            Err(e) => {
                let _ = tx.send(Err(e.to_string()));
                return Ok(());
            }
        };
        loop {
            let stopping = stop2.load(Ordering::Relaxed);
            if !stopping {
                client.wait(Duration::from_millis(250))?;
            }
            let cs = client.closures()?;
            let acks = client.acks()?;
            let (m, cv) = &*w2;
            let mut g = m.lock().map_err(|_| anyhow!("watcher lock poisoned"))?;
            for c in cs {
                if print {
                    println!(
                        "closure: frame {} -> frame {} (distance {:.4})",
                        c.query_seq, c.match_seq, c.distance
                    );
                }
                g.closures.push(c);
            }
            for a in &acks {
                if a.is_end_of_stream() {
                    g.end_of_stream = true;
                } else {
                    g.last_acked = Some(g.last_acked.map_or(a.seq, |s| s.max(a.seq)));
                }
            }
            cv.notify_all();
            if stopping {
                return Ok(());
            }
        }
    });
    rx.recv()
        .map_err(|_| anyhow!("watcher thread ended"))?
        .map_err(|e| anyhow!("connect the closure watcher: {e}"))?;

    let mk = |name: &'static str| -> Result<Service> {
        Ok(Service {
            name,
            exe: binary(name)?,
            child: None,
            restarts: 0,
            consecutive: 0,
            finished: false,
        })
    };
    let mut mapper = mk("dejavu-mapper")?;
    let mut extractor = mk("dejavu-extractor")?;
    let mut ingest = mk("dejavu-ingest")?;

    let result = (|| -> Result<bool> {
        // mapper first: ready when it answers
        mapper.spawn(&eff, &[])?;
        let probe = Client::connect_with_signals(
            &cfg,
            &format!("dejavu-up-probe-{}", std::process::id()),
            false,
        )?;
        let t = Instant::now();
        loop {
            if let Some(ok) = mapper.poll() {
                bail!(
                    "dejavu-mapper exited ({}) during start-up; see its error above",
                    if ok { "status 0" } else { "failure" }
                );
            }
            if probe.stats(Duration::from_millis(500)).is_ok() {
                break;
            }
            if t.elapsed() > Duration::from_secs(60) {
                bail!("dejavu-mapper did not answer within 60 s");
            }
        }
        drop(probe);
        // extractor: ready when it announces itself (DONE_RESET) on frames/done
        let ports = dejavu_protocol::Ports::with_signals(
            &cfg,
            &format!("dejavu-up-ready-{}", std::process::id()),
            false,
        )?;
        let ready = ports.listener(&ports.names.frames_done())?;
        extractor.spawn(&eff, &[])?;
        let t = Instant::now();
        loop {
            let mut up = false;
            ready
                .timed_wait(|_| up = true, Duration::from_millis(500))
                .map_err(|e| anyhow!("frames/done wait: {e:?}"))?;
            if up {
                break;
            }
            if let Some(ok) = extractor.poll() {
                bail!(
                    "dejavu-extractor exited ({}) during start-up; see its error above",
                    if ok { "status 0" } else { "failure" }
                );
            }
            if t.elapsed() > Duration::from_secs(300) {
                bail!("dejavu-extractor not ready within 300 s");
            }
            if stop.load(Ordering::Relaxed) {
                return Ok(true);
            }
        }
        drop(ready);
        drop(ports);
        ingest.spawn(&eff, &[])?;

        // supervise: sleep until a child changes state or a signal arrives
        loop {
            for sig in signals.wait() {
                if sig == SIGINT || sig == SIGTERM {
                    return Ok(true);
                }
            }
            let mut services = [&mut ingest, &mut extractor, &mut mapper];
            for s in services.iter_mut() {
                let Some(ok) = s.poll() else { continue };
                if ok && s.name != "dejavu-mapper" {
                    s.finished = true;
                    continue;
                }
                if s.restarts >= cfg.system.max_restarts {
                    bail!("{} crashed {} times; giving up", s.name, s.restarts + 1);
                }
                let backoff = cfg
                    .system
                    .restart_backoff_ms
                    .saturating_mul(1u64 << s.consecutive.min(16))
                    .min(cfg.system.restart_backoff_max_ms);
                eprintln!("[up] {} exited abnormally; restarting in {backoff} ms", s.name);
                std::thread::sleep(Duration::from_millis(backoff));
                let _ = dejavu_protocol::ports::cleanup_dead_nodes(&ice);
                // a restarted ingest resumes after the last acknowledged frame instead of frame 0
                // (what was published after it is sent again; the mapper drops seqs it holds)
                let mut extra = Vec::new();
                if s.name == "dejavu-ingest" {
                    let last =
                        watched.0.lock().map_err(|_| anyhow!("watcher lock poisoned"))?.last_acked;
                    if let Some(n) = last {
                        eprintln!(
                            "[up] dejavu-ingest resumes after seq {n} (last acknowledged by the mapper)"
                        );
                        extra = vec!["--resume-after".to_owned(), n.to_string()];
                    }
                }
                s.spawn(&eff, &extra)?;
                s.restarts += 1;
                s.consecutive += 1;
            }
            if ingest.finished && extractor.finished {
                // the mapper acknowledges end of stream after the last descriptor
                let (m, cv) = &*watched;
                let g = m.lock().map_err(|_| anyhow!("watcher lock poisoned"))?;
                let (g, _) = cv
                    .wait_timeout_while(g, Duration::from_secs(30), |w| !w.end_of_stream)
                    .map_err(|_| anyhow!("watcher lock poisoned"))?;
                if !g.end_of_stream {
                    eprintln!("[up] the mapper did not acknowledge end of stream within 30 s");
                }
                return Ok(false);
            }
        }
    })();

    let interrupted = match &result {
        Ok(i) => *i,
        Err(_) => false,
    };
    // statistics before the mapper stops
    let stats_client = Client::connect_with_signals(
        &cfg,
        &format!("dejavu-up-stats-{}", std::process::id()),
        false,
    )
    .ok();
    let stats = if mapper.child.is_some() {
        stats_client.as_ref().and_then(|c| c.stats(Duration::from_secs(5)).ok())
    } else {
        None
    };
    ingest.stop();
    extractor.stop();
    mapper.stop();
    stop.store(true, Ordering::Relaxed);
    handle.close();
    let watcher_result = watcher.join().map_err(|_| anyhow!("watcher thread panicked"))?;
    let closures = std::mem::take(
        &mut watched.0.lock().map_err(|_| anyhow!("watcher lock poisoned"))?.closures,
    );
    let _ = std::fs::remove_dir_all(&run_dir);
    result?;
    watcher_result?;
    Ok(Summary {
        closures,
        stats,
        restarts: vec![
            ("ingest".into(), ingest.restarts),
            ("extractor".into(), extractor.restarts),
            ("mapper".into(), mapper.restarts),
        ],
        interrupted,
        wall: started.elapsed(),
        backend: cfg.model.backend.clone(),
    })
}
