//! `dejavu query --config FILE --seq N --k 5`: best k matches of a stored frame.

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
    /// The stored frame whose neighbours are wanted.
    #[arg(long)]
    pub seq: u64,
    #[arg(long, default_value_t = 5)]
    pub k: u32,
    /// Seconds to wait for the mapper (finite, 0 to 86400).
    #[arg(long, value_name = "SECONDS", default_value = "5", value_parser = crate::duration::seconds)]
    pub timeout: Duration,
}

pub fn run(a: Args) -> Result<()> {
    let cfg = Config::load(&a.config)?;
    let client =
        Client::connect_queries(&cfg.endpoint(), &format!("dejavu-query-{}", std::process::id()))?;
    let r = client.query_seq(a.seq, a.k, a.timeout)?;
    println!(
        "best {} match(es) of seq {} (map: {} frames, layer {}):",
        r.matches.len(),
        a.seq,
        r.stats.frames,
        r.stats.layer
    );
    println!("| rank | seq | distance |\n| ---: | ---: | ---: |");
    for (i, m) in r.matches.iter().enumerate() {
        println!("| {} | {} | {:.5} |", i + 1, m.seq, m.distance);
    }
    Ok(())
}
