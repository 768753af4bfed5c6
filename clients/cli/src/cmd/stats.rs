//! `dejavu stats --config FILE`: map statistics and per-stage latency (p50/p90/p99/max).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use dejavu_client::Client;
use dejavu_config::Config;

#[derive(clap::Args)]
pub struct Args {
    /// Pipeline configuration (its system.prefix names the pipeline).
    #[arg(long)]
    pub config: PathBuf,
    /// Seconds to wait for the mapper (finite, 0 to 86400).
    #[arg(long, value_name = "SECONDS", default_value = "5", value_parser = crate::duration::seconds)]
    pub timeout: Duration,
}

pub fn run(a: Args) -> Result<()> {
    let cfg = Config::load(&a.config)?;
    let client =
        Client::connect_queries(&cfg.endpoint(), &format!("dejavu-stats-{}", std::process::id()))?;
    let r = client.stats(a.timeout)?;
    let s = &r.stats;
    println!(
        "map: {} frames (seqs {}..={}), model {} layer {} dim {}; this mapper process: {} received, {} rejected, {} not stored (not keyframes), {} closures, {:.2} frames/s",
        s.frames,
        s.first_seq,
        s.last_seq,
        s.model,
        s.layer,
        s.dim,
        s.received,
        s.rejected,
        s.not_stored,
        s.closures,
        s.frames_per_s
    );
    if s.write_blocked() {
        println!(
            "writes to the map file are refused (the disk full?): the mapper holds the frame it could not store, takes no more descriptors and tries again every second"
        );
    }
    println!("\n{}", dejavu_telemetry::render_table(&r.stages));
    Ok(())
}
