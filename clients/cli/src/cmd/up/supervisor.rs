//! The [`Supervisor`]: start order, readiness, restart policy and shutdown of one pipeline.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use dejavu_client::{Client, Options as ClientOptions};
use dejavu_config::{Backend, Config};
use signal_hook::consts::{SIGCHLD, SIGINT, SIGTERM};
use signal_hook::iterator::Signals;

use super::lock::PrefixLock;
use super::run_dir::RunFolder;
use super::service::{Exit, Service};
use super::summary::Summary;
use super::watcher::Watcher;

/// What `supervise` can change beyond the config.
pub struct Options {
    pub print_closures: bool,
    /// Overrides `model.backend`.
    pub backend: Option<Backend>,
}

/// A service stopped with [`dejavu_protocol::EXIT_PERMANENT`]: the pipeline was stopped, the
/// service not restarted. `dejavu up` exits with the same status.
#[derive(Debug)]
pub struct Permanent {
    pub service: &'static str,
    /// The service's last stderr line (its error).
    pub message: String,
}

impl std::fmt::Display for Permanent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} stopped on an error a restart cannot fix (exit status {}; pipeline stopped): {}",
            self.service,
            dejavu_protocol::EXIT_PERMANENT,
            self.message
        )
    }
}

impl std::error::Error for Permanent {}

/// How a run ended without an error.
#[derive(PartialEq)]
enum Ended {
    /// The finite source was drained and acknowledged.
    Finished,
    /// SIGINT / SIGTERM.
    Interrupted,
}

const INGEST: usize = 0;
const EXTRACTOR: usize = 1;
const MAPPER: usize = 2;

/// One pipeline's processes and what the supervisor holds for them. Field order is drop order:
/// the run folder goes before the prefix lock is released.
pub struct Supervisor {
    cfg: Config,
    /// ingest, extractor, mapper.
    services: [Service; 3],
    watcher: Watcher,
    signals: Signals,
    run: RunFolder,
    lock: PrefixLock,
    started: Instant,
}

/// Runs the pipeline of `cfg` to completion (finite source) or until SIGINT/SIGTERM.
pub fn supervise(cfg: Config, opts: &Options) -> Result<Summary> {
    Supervisor::new(cfg, opts)?.run()
}

impl Supervisor {
    /// Checks what can be checked before any service starts, takes the prefix's lock, cleans
    /// what dead processes left and writes the run folder.
    pub fn new(mut cfg: Config, opts: &Options) -> Result<Self> {
        let started = Instant::now();
        if let Some(b) = opts.backend {
            cfg.model.backend = b;
        }
        // A CPU layout this machine cannot give is refused here, before any service starts.
        let layout = cfg.cpu.resolved(&dejavu_sched::current_affinity()?);
        for (key, cpus) in layout.keyed() {
            dejavu_sched::check(key, cpus)
                .with_context(|| format!("config {}", cfg.path.display()))?;
        }
        let services = [
            Service::new("dejavu-ingest")?,
            Service::new("dejavu-extractor")?,
            Service::new("dejavu-mapper")?,
        ];
        let runtime = dejavu_protocol::runtime::dir()?;
        let lock = PrefixLock::acquire(&runtime, &cfg.system.prefix)?;
        let ice = dejavu_protocol::ports::iceoryx2_config(&cfg.system.iceoryx2_config)?;
        let (cleaned, failed) = dejavu_protocol::ports::cleanup_dead_nodes(&ice);
        if cleaned + failed > 0 {
            eprintln!(
                "[up] removed resources of {cleaned} dead iceoryx2 node(s) ({failed} could not be removed)"
            );
        }
        // every service reads the same effective config (paths resolved)
        let run = RunFolder::create(&lock.folder, &cfg.to_toml()?)?;
        if let Some(d) = cfg.mapper.map_file.parent() {
            use std::os::unix::fs::DirBuilderExt;
            std::fs::DirBuilder::new().recursive(true).mode(0o700).create(d).map_err(|e| {
                Permanent {
                    service: "dejavu up",
                    message: format!(
                        "mapper.map_file = {}: cannot create its folder {}: {e}",
                        cfg.mapper.map_file.display(),
                        d.display()
                    ),
                }
            })?;
        }
        let signals =
            Signals::new([SIGCHLD, SIGINT, SIGTERM]).context("install signal handlers")?;
        let watcher = Watcher::start(&cfg, opts.print_closures)?;
        Ok(Self { cfg, services, watcher, signals, run, lock, started })
    }

    /// Starts the services, supervises them, stops them and reports.
    pub fn run(mut self) -> Result<Summary> {
        let result = match self.start() {
            Ok(None) => self.supervise(),
            Ok(Some(e)) => Ok(e),
            Err(e) => Err(e),
        };
        self.finish(result)
    }

    fn spawn(&mut self, i: usize, extra: &[String]) -> Result<()> {
        let fd = self.lock.fd();
        self.services[i].spawn(&self.run.config, extra, fd)
    }

    /// SIGINT / SIGTERM received since the last look (without waiting).
    fn interrupted(&mut self) -> bool {
        self.signals.pending().any(|s| s == SIGINT || s == SIGTERM)
    }

    /// The error for a service that ended while it was starting.
    fn start_failure(&self, i: usize, exit: Exit) -> anyhow::Error {
        let name = self.services[i].name;
        match exit {
            Exit::Permanent(message) => Permanent { service: name, message }.into(),
            Exit::Success => anyhow!("{name} exited (status 0) during start-up"),
            Exit::Crash { status, last_line } => {
                anyhow!("{name} exited ({status}) during start-up: {last_line}")
            }
        }
    }

    /// Mapper (ready when it answers a stats query), extractor (ready when it announces itself
    /// on `frames/done`), then ingest. `Some(Interrupted)` when a signal came first.
    fn start(&mut self) -> Result<Option<Ended>> {
        let pid = std::process::id();
        self.spawn(MAPPER, &[])?;
        let probe_opts = ClientOptions { handle_signals: false, ..ClientOptions::QUERIES };
        let probe = Client::connect_with(
            &self.cfg.endpoint(),
            &format!("dejavu-up-probe-{pid}"),
            probe_opts,
        )?;
        let t = Instant::now();
        loop {
            if let Some(exit) = self.services[MAPPER].poll() {
                return Err(self.start_failure(MAPPER, exit));
            }
            if probe.stats(Duration::from_millis(500)).is_ok() {
                break;
            }
            if self.interrupted() {
                return Ok(Some(Ended::Interrupted));
            }
            if t.elapsed() > Duration::from_secs(60) {
                bail!("dejavu-mapper did not answer within 60 s");
            }
        }
        drop(probe);
        let ports = dejavu_protocol::Ports::with_signals(
            &self.cfg.endpoint(),
            &format!("dejavu-up-ready-{pid}"),
            false,
        )?;
        let ready = ports.listener(&ports.names.frames_done())?;
        self.spawn(EXTRACTOR, &[])?;
        let t = Instant::now();
        loop {
            let mut up = false;
            // a child's exit (SIGCHLD) interrupts the wait: no error, its status is read below
            // (iceoryx2's ListenerWaitError::InterruptSignal; this crate does not name iceoryx2)
            if let Err(e) = ready.timed_wait(|_| up = true, Duration::from_millis(200))
                && format!("{e:?}") != "InterruptSignal"
            {
                bail!("frames/done wait: {e:?}");
            }
            if up {
                break;
            }
            if let Some(exit) = self.services[EXTRACTOR].poll() {
                return Err(self.start_failure(EXTRACTOR, exit));
            }
            if let Some(exit) = self.services[MAPPER].poll() {
                return Err(self.start_failure(MAPPER, exit));
            }
            if self.interrupted() {
                return Ok(Some(Ended::Interrupted));
            }
            if t.elapsed() > Duration::from_secs(300) {
                bail!("dejavu-extractor not ready within 300 s");
            }
        }
        self.spawn(INGEST, &[])?;
        Ok(None)
    }

    /// Sleeps until a child changes state or a signal arrives; restarts crashed services.
    fn supervise(&mut self) -> Result<Ended> {
        loop {
            if self.signals.wait().any(|s| s == SIGINT || s == SIGTERM) {
                return Ok(Ended::Interrupted);
            }
            for i in [INGEST, EXTRACTOR, MAPPER] {
                let Some(exit) = self.services[i].poll() else { continue };
                let (status, last_line) = match exit {
                    Exit::Success if i != MAPPER => {
                        self.services[i].finished = true;
                        continue;
                    }
                    Exit::Permanent(message) => {
                        return Err(Permanent { service: self.services[i].name, message }.into());
                    }
                    Exit::Success => ("exit status 0".to_owned(), String::new()),
                    Exit::Crash { status, .. }
                        if i == EXTRACTOR && self.services[INGEST].finished =>
                    {
                        // ingest exits 0 only once the extractor said it leaves (every frame
                        // stored): the extractor has nothing left to do
                        eprintln!(
                            "[up] dejavu-extractor exited ({status}) after its work was done; not restarted"
                        );
                        self.services[i].finished = true;
                        continue;
                    }
                    Exit::Crash { status, last_line } => (status, last_line),
                };
                self.restart(i, &status, &last_line)?;
            }
            if self.services[INGEST].finished && self.services[EXTRACTOR].finished {
                // the mapper acknowledges end of stream after the last descriptor
                if !self.watcher.wait_end_of_stream(Duration::from_secs(30))? {
                    eprintln!("[up] the mapper did not acknowledge end of stream within 30 s");
                }
                return Ok(Ended::Finished);
            }
        }
    }

    /// Restarts service `i` after its backoff, or gives up after `system.max_restarts`.
    fn restart(&mut self, i: usize, status: &str, last_line: &str) -> Result<()> {
        let sys = &self.cfg.system;
        let s = &self.services[i];
        if s.restarts >= sys.max_restarts {
            bail!(
                "{} crashed {} times; giving up (last: {status}: {last_line})",
                s.name,
                s.restarts + 1
            );
        }
        let backoff = sys
            .restart_backoff_ms
            .saturating_mul(1u64 << s.consecutive.min(16))
            .min(sys.restart_backoff_max_ms);
        eprintln!("[up] {} exited abnormally ({status}); restarting in {backoff} ms", s.name);
        std::thread::sleep(Duration::from_millis(backoff));
        if let Ok(ice) = dejavu_protocol::ports::iceoryx2_config(&self.cfg.system.iceoryx2_config) {
            dejavu_protocol::ports::cleanup_dead_nodes(&ice);
        }
        // a restarted ingest resumes after the last acknowledged frame instead of frame 0
        // (what was published after it is sent again; the mapper drops seqs it holds)
        let mut extra = Vec::new();
        if i == INGEST
            && let Some(n) = self.watcher.last_acked()
        {
            eprintln!("[up] dejavu-ingest resumes after seq {n} (last acknowledged by the mapper)");
            extra = vec!["--resume-after".to_owned(), n.to_string()];
        }
        self.spawn(i, &extra)?;
        let s = &mut self.services[i];
        s.restarts += 1;
        s.consecutive += 1;
        Ok(())
    }

    /// Statistics (after a run that ended well), every service stopped, the report.
    fn finish(mut self, result: Result<Ended>) -> Result<Summary> {
        let stats = match &result {
            Ok(_) if self.services[MAPPER].running() => {
                let opts = ClientOptions { handle_signals: false, ..ClientOptions::QUERIES };
                let name = format!("dejavu-up-stats-{}", std::process::id());
                Client::connect_with(&self.cfg.endpoint(), &name, opts)
                    .ok()
                    .and_then(|c| c.stats(Duration::from_secs(5)).ok())
            }
            _ => None,
        };
        for s in &mut self.services {
            s.stop();
        }
        let progress = self.watcher.finish();
        let ended = result?;
        let progress = progress?;
        let [ingest, extractor, mapper] = &self.services;
        Ok(Summary {
            closures: progress.closures,
            recent_closures: progress.recent.into_iter().collect(),
            stats,
            restarts: vec![
                ("ingest".into(), ingest.restarts),
                ("extractor".into(), extractor.restarts),
                ("mapper".into(), mapper.restarts),
            ],
            interrupted: ended == Ended::Interrupted,
            wall: self.started.elapsed(),
            backend: self.cfg.model.backend.to_string(),
        })
    }
}
