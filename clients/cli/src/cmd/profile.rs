//! `dejavu profile --config FILE --out reports/latency.md [--backends cpu,gpu,software]`: runs
//! the configured (finite) sequence through the real processes once per backend and writes the
//! per-stage latency table side by side: the running system's version of the paper's Table III.
//! The source is one run per backend, its traversals one stream even with
//! `source.session_per_folder` (which `dejavu up` plays as a session each).
//!
//! Before a run, the backend's device is probed in this process (wgpu adapter enumeration): a
//! backend whose device is missing (`gpu` on a machine without a hardware GPU, `software`
//! without Mesa lavapipe / llvmpipe) is not run, and its column says why. `software` is wgpu on
//! a CPU rasteriser, about 50x slower than the CPU backend: use `--max-frames` to keep it short.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use dejavu_config::{Backend, Config};
use dejavu_engine_wgpu::{AdapterChoice, probe};
use dejavu_telemetry::Stage;

use super::up::{Options, Summary, supervise};

#[derive(clap::Args)]
pub struct Args {
    /// Pipeline configuration with a finite source.
    #[arg(long)]
    pub config: PathBuf,
    /// Where the markdown report goes.
    #[arg(long, default_value = "reports/latency.md")]
    pub out: PathBuf,
    /// Backends to profile, comma separated: cpu, gpu (hardware GPU through wgpu), auto,
    /// software (wgpu on Mesa lavapipe / llvmpipe). A backend whose device is missing gets a
    /// column saying why.
    #[arg(long, value_enum, default_value = "cpu,gpu", value_delimiter = ',')]
    pub backends: Vec<Backend>,
    /// Profile only the first N frames of the sequence (0 = the config's source.max_frames).
    /// The same N for every backend, so the columns compare the same frames.
    #[arg(long, default_value_t = 0)]
    pub max_frames: u64,
}

/// One column of the report.
struct Column {
    backend: Backend,
    /// The device the extractor runs on (adapter description), or why it is missing.
    device: Result<String, String>,
    summary: Option<Summary>,
}

/// The device backend `b` would run on, or why there is none (probed in this process).
fn device_of(b: Backend, threads: usize) -> Result<String, String> {
    let cpu = || format!("CPU backend, {threads} thread(s)");
    match b {
        Backend::Cpu => Ok(cpu()),
        Backend::Gpu => probe(AdapterChoice::Hardware).map_err(|e| e.to_string()),
        Backend::Software => probe(AdapterChoice::Software).map_err(|e| e.to_string()),
        Backend::Auto => {
            Ok(probe(AdapterChoice::Hardware).unwrap_or_else(|e| format!("{} (auto: {e})", cpu())))
        }
    }
}

pub fn run(a: Args) -> Result<()> {
    let mut base = Config::load(&a.config)?;
    if a.max_frames > 0 {
        base.source.max_frames = a.max_frames;
    }
    if base.source.repeat && base.source.max_frames == 0 {
        bail!(
            "{}: source.loop = true never ends; profile needs a finite source (or --max-frames)",
            a.config.display()
        );
    }
    let threads = if base.model.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        base.model.threads
    };
    let mut cols = Vec::new();
    for &b in &a.backends {
        let device = device_of(b, threads);
        let summary = match &device {
            Err(why) => {
                eprintln!("backend {b}: missing: {why}");
                None
            }
            Ok(dev) => {
                let mut cfg = base.clone();
                // each run: its own services and a fresh map, so every frame is inserted and timed
                cfg.system.prefix =
                    format!("{}-profile-{}-{b}", base.system.prefix, std::process::id());
                let map = std::env::temp_dir()
                    .join(format!("dejavu-profile-{}-{b}.djm", std::process::id()));
                let _ = std::fs::remove_file(&map);
                cfg.mapper.map_file = map.clone();
                eprintln!("profiling backend {b} on {dev} ...");
                let r = supervise(cfg, &Options { print_closures: false, backend: Some(b) });
                let _ = std::fs::remove_file(&map);
                match r {
                    Ok(s) => Some(s),
                    Err(e) => {
                        let why = dejavu_telemetry::error_chain(e.as_ref());
                        eprintln!("backend {b}: run failed: {why}");
                        cols.push(Column {
                            backend: b,
                            device: Err(format!("run failed: {why}")),
                            summary: None,
                        });
                        continue;
                    }
                }
            }
        };
        cols.push(Column { backend: b, device, summary });
    }
    let md = render(&a, &base, &cols);
    if let Some(d) = a.out.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("create {}", d.display()))?;
    }
    std::fs::write(&a.out, &md).with_context(|| format!("write {}", a.out.display()))?;
    print!("{md}");
    eprintln!("wrote {}", a.out.display());
    Ok(())
}

fn render(a: &Args, base: &Config, cols: &[Column]) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# Per-stage latency of the running system\n");
    let frames =
        if a.max_frames > 0 { format!(" --max-frames {}", a.max_frames) } else { String::new() };
    let _ = writeln!(
        md,
        "Command: `dejavu profile --config {} --out {} --backends {}{frames}`  ",
        a.config.display(),
        a.out.display(),
        a.backends.iter().map(|b| b.name()).collect::<Vec<_>>().join(",")
    );
    let source = match &base.source.manifest {
        Some(m) => format!("manifest {}", m.display()),
        None => format!("folders {:?}", base.source.folders),
    };
    let mut limit = if base.source.max_frames > 0 {
        format!(", first {} frames", base.source.max_frames)
    } else {
        String::new()
    };
    if base.source.session_per_folder {
        // `dejavu up` runs each traversal as a session; the stages' times are one run's
        limit.push_str(", its traversals as one stream (one run per backend)");
    }
    let _ = writeln!(
        md,
        "Model {} layers {:?}, source {source}{limit}.  ",
        base.model.name, base.model.layers
    );
    let layout = match dejavu_sched::current_affinity() {
        Ok(allowed) => {
            let l = base.cpu.resolved(&allowed);
            let show =
                |v: &[usize]| if v.is_empty() { "any".to_string() } else { format!("{v:?}") };
            format!(
                "ingest {}, extractor {} (workers {}), mapper {}; extractor slice {} (CPUs {allowed:?})",
                show(&l.ingest),
                show(&l.extractor),
                show(&l.extractor_workers),
                show(&l.mapper),
                if base.cpu.extractor_slice_us > 0 {
                    format!("{} µs", base.cpu.extractor_slice_us)
                } else {
                    "default".into()
                }
            )
        }
        Err(e) => format!("unknown ({e})"),
    };
    let _ = writeln!(md, "CPU layout: {layout}.\n");
    let _ = writeln!(md, "## Table III (running system): p50 / p99 per stage\n");
    let mut head = String::from("| stage |");
    let mut rule = String::from("| --- |");
    for c in cols {
        let _ = write!(head, " {b} p50 | {b} p99 |", b = c.backend);
        rule.push_str(" ---: | ---: |");
    }
    let _ = writeln!(md, "{head}\n{rule}");
    fn stats(c: &Column) -> Option<&dejavu_client::Reply> {
        c.summary.as_ref().and_then(|s| s.stats.as_ref())
    }
    for st in Stage::ALL {
        let mut row = format!("| {} |", st.display_name());
        for c in cols {
            match (
                &c.device,
                stats(c).and_then(|r| r.stages.iter().find(|x| x.stage == st as u32).copied()),
            ) {
                (Err(_), _) => row.push_str(" missing | missing |"),
                (Ok(_), Some(x)) => {
                    let _ = write!(
                        row,
                        " {} | {} |",
                        dejavu_telemetry::format_ns(x.p50_ns),
                        dejavu_telemetry::format_ns(x.p99_ns)
                    );
                }
                (Ok(_), None) => row.push_str(" - | - |"),
            }
        }
        let _ = writeln!(md, "{row}");
    }
    let mut fps = String::from("| frames/s (mapper) |");
    for c in cols {
        match stats(c) {
            Some(r) => {
                let _ = write!(fps, " {:.2} | |", r.stats.frames_per_s);
            }
            None => fps.push_str(" missing | |"),
        }
    }
    let _ = writeln!(md, "{fps}\n");
    let _ = writeln!(md, "Devices:\n");
    for c in cols {
        match &c.device {
            Ok(d) => {
                let _ = writeln!(md, "- {}: {d}", c.backend);
            }
            Err(why) => {
                let _ = writeln!(md, "- {}: **missing**: {why}", c.backend);
            }
        }
    }
    md.push('\n');
    for c in cols {
        if let Some(s) = &c.summary {
            let _ = writeln!(md, "## Backend {}\n", c.backend);
            md.push_str(&s.render());
            md.push('\n');
        }
    }
    md
}
