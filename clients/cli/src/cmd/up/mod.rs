//! `dejavu up --config FILE`: starts ingest, extractor and mapper as separate OS processes
//! (binaries beside the `dejavu` executable), supervises them and prints a summary.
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
