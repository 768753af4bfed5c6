//! `dejavu up --config FILE [--session NAME]`: starts ingest, extractor and mapper as separate
//! OS processes (binaries beside the `dejavu` executable), supervises them and prints a summary.
//! The run's frames go into the map session `--session` names (default: the start time in
//! UTC), passed to the mapper as `mapper.session` in the effective config, so that a restarted
//! mapper continues the same session. With `source.session_per_folder` each folder (each
//! traversal of a two-run manifest) is a run of its own, in the session `<session>.<folder
//! name>` ([`traversals`]), one after the other.
//!
//! Start: one pipeline per `system.prefix` (a lock in the private runtime folder, [`lock`]);
//! resources of dead iceoryx2 nodes and run folders of a killed supervisor are removed; the
//! effective config goes to a private run folder ([`run_dir`]); the mapper starts first (answers
//! a stats query when ready), then the extractor (ready when it announces itself on
//! `frames/done`), then ingest. The services die with the supervisor ([`service`]). A service
//! that crashes is restarted after a backoff that doubles per consecutive crash
//! (`system.restart_backoff_ms` .. `restart_backoff_max_ms`, at most `system.max_restarts`
//! times); a restarted ingest resumes after the last frame the mapper acknowledged
//! (`dejavu-ingest --resume-after SEQ`), not at frame 0. A service that exits with
//! [`dejavu_protocol::EXIT_PERMANENT`] is not restarted: the pipeline stops at once and its
//! error is the last line printed ([`Permanent`]). Ctrl-C / SIGTERM stops every service
//! (SIGTERM, then SIGKILL after 5 s). A finite source ends the run: ingest exits, the extractor
//! drains and exits, the mapper acknowledges end of stream, the summary is printed and the
//! mapper is stopped. The supervisor keeps counters and a bounded window of recent closures
//! ([`watcher`]), never every closure.

mod lock;
mod run_dir;
mod service;
mod summary;
mod supervisor;
mod traversals;
mod watcher;

use std::path::PathBuf;

use anyhow::Result;
use dejavu_config::Config;

pub use summary::Summary;
pub use supervisor::{Options, Permanent, supervise};

#[derive(clap::Args)]
pub struct Args {
    /// Pipeline configuration (TOML), e.g. configs/default.toml.
    #[arg(long)]
    pub config: PathBuf,
    /// Print each loop closure as it arrives.
    #[arg(long)]
    pub print_closures: bool,
    /// The map session this run stores its frames in (docs/MAPFILE.md, Sessions): the map's
    /// newest session when it has this name (the run continues it), else a new session.
    /// Default:
    /// `mapper.session` when the config sets it, else the start time in UTC
    /// (e.g. 2026-12-24T01:23:45Z), so that every run is a session of its own. 1-64 bytes of
    /// ASCII letters, digits and `-_.:+@`.
    #[arg(long, value_name = "NAME")]
    pub session: Option<String>,
}

/// `t` (seconds since the Unix epoch) as a UTC time stamp `YYYY-MM-DDTHH:MM:SSZ`.
pub fn utc_stamp(t: u64) -> String {
    let (days, secs) = (t / 86_400, t % 86_400);
    // days since 1970-01-01 to a civil date (Howard Hinnant's algorithm)
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        secs / 3600,
        secs % 3600 / 60,
        secs % 60
    )
}

pub fn run(a: Args) -> Result<()> {
    let mut cfg = Config::load(&a.config)?;
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let session = a.session.or(cfg.mapper.session.take()).unwrap_or_else(|| utc_stamp(now));
    cfg.mapper.session = Some(session.clone());
    cfg.validate().map_err(|e| anyhow::anyhow!("--session {session:?}: {e}"))?;
    let runs = traversals::plan(&cfg, &session)?;
    let opts = Options { print_closures: a.print_closures, backend: None };
    for (i, run) in runs.into_iter().enumerate() {
        if cfg.source.session_per_folder {
            eprintln!("[up] folder {}: {} as session {}", i + 1, run.label, run.session);
        }
        if let Some(why) = &run.skipped {
            eprintln!("[up] skipped: {why}");
            continue;
        }
        let s = supervise(run.cfg, &opts)?;
        print!("{}", s.render());
        if s.interrupted {
            eprintln!("stopped by signal");
            break;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::utc_stamp;

    #[test]
    fn utc_stamps_are_civil_dates() {
        assert_eq!(utc_stamp(0), "1970-01-01T00:00:00Z");
        assert_eq!(utc_stamp(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(utc_stamp(1_798_075_425), "2026-12-24T01:23:45Z");
        assert!(dejavu_config::Config::parse(
            &format!("[source]\nfolders = [\"f\"]\n[model]\nlayers = [\"l\"]\n[mapper]\nlayer = \"l\"\nmap_file = \"m\"\nexclude_window = 1\nsession = \"{}\"\n", utc_stamp(1_798_075_425)),
            std::path::Path::new("a.toml")
        )
        .is_ok());
    }
}
