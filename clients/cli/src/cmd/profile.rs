//! `dejavu profile --config FILE --out reports/latency.md`: runs the configured (finite)
//! sequence through the real processes once per backend and writes the per-stage latency table:
//! the running system's version of the paper's Table III (one column per backend).

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use dejavu_protocol::Config;
use dejavu_telemetry::Stage;

use super::up::{Options, supervise};

#[derive(clap::Args)]
pub struct Args {
    /// Pipeline configuration with a finite source.
    #[arg(long)]
    pub config: PathBuf,
    /// Where the markdown report goes.
    #[arg(long, default_value = "reports/latency.md")]
    pub out: PathBuf,
    /// Backends to profile, comma separated (cpu, gpu, auto). A backend that cannot start is
    /// reported as unavailable.
    #[arg(long, default_value = "cpu", value_delimiter = ',')]
    pub backends: Vec<String>,
}

pub fn run(a: Args) -> Result<()> {
    let base = Config::load(&a.config)?;
    if base.source.repeat {
        bail!("{}: source.loop = true never ends; profile needs a finite source", a.config.display());
    }
    let mut runs = Vec::new();
    for b in &a.backends {
        let mut cfg = base.clone();
        // each run: its own services and a fresh map, so every frame is inserted and timed
        cfg.system.prefix = format!("{}-profile-{}-{b}", base.system.prefix, std::process::id());
        let map = std::env::temp_dir().join(format!("dejavu-profile-{}-{b}.djm", std::process::id()));
        let _ = std::fs::remove_file(&map);
        cfg.mapper.map_file = map.clone();
        eprintln!("profiling backend {b} ...");
        let r = supervise(cfg, &Options { print_closures: false, backend: Some(b.clone()) });
        let _ = std::fs::remove_file(&map);
        match r {
            Ok(s) => runs.push((b.clone(), Some(s))),
            Err(e) => {
                eprintln!("backend {b}: unavailable: {e:#}");
                runs.push((b.clone(), None));
            }
        }
    }
    let mut md = String::new();
    let _ = writeln!(md, "# Per-stage latency of the running system\n");
    let _ = writeln!(md, "Command: `dejavu profile --config {} --out {} --backends {}`  ", a.config.display(), a.out.display(), a.backends.join(","));
    let _ = writeln!(md, "Model {} layers {:?}, source {:?}{}.\n", base.model.name, base.model.layers, base.source.folders, base.source.manifest.as_ref().map(|m| format!(" manifest {}", m.display())).unwrap_or_default());
    let _ = writeln!(md, "## Table III (running system): p50 per stage\n");
    let mut head = String::from("| stage |");
    let mut rule = String::from("| --- |");
    for (b, _) in &runs {
        let _ = write!(head, " {b} p50 | {b} p99 |");
        rule.push_str(" ---: | ---: |");
    }
    let _ = writeln!(md, "{head}\n{rule}");
    for st in Stage::ALL {
        let mut row = format!("| {} |", st.display_name());
        for (_, s) in &runs {
            let cell = s.as_ref().and_then(|s| s.stats.as_ref()).and_then(|r| r.stages.iter().find(|x| x.stage == st as u32).copied());
            match cell {
                Some(c) => {
                    let _ = write!(row, " {} | {} |", dejavu_telemetry::format_ns(c.p50_ns), dejavu_telemetry::format_ns(c.p99_ns));
                }
                None => row.push_str(" - | - |"),
            }
        }
        let _ = writeln!(md, "{row}");
    }
    let mut fps = String::from("| frames/s |");
    for (_, s) in &runs {
        match s.as_ref().and_then(|s| s.stats.as_ref()) {
            Some(r) => {
                let _ = write!(fps, " {:.2} | |", r.stats.frames_per_s);
            }
            None => fps.push_str(" unavailable | |"),
        }
    }
    let _ = writeln!(md, "{fps}\n");
    for (b, s) in &runs {
        let _ = writeln!(md, "## Backend {b}\n");
        match s {
            Some(s) => md.push_str(&s.render()),
            None => md.push_str("unavailable (the extractor could not open this backend)\n"),
        }
        md.push('\n');
    }
    if let Some(d) = a.out.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("create {}", d.display()))?;
    }
    std::fs::write(&a.out, &md).with_context(|| format!("write {}", a.out.display()))?;
    print!("{md}");
    eprintln!("wrote {}", a.out.display());
    Ok(())
}
