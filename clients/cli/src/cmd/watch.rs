//! `dejavu watch --config FILE`: prints loop closures as the mapper publishes them.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use dejavu_client::Client;
use dejavu_protocol::Config;

#[derive(clap::Args)]
pub struct Args {
    /// Pipeline configuration (its system.prefix names the pipeline).
    #[arg(long)]
    pub config: PathBuf,
    /// Also print map acknowledgements.
    #[arg(long)]
    pub acks: bool,
}

pub fn run(a: Args) -> Result<()> {
    let cfg = Config::load(&a.config)?;
    let client = Client::connect(&cfg, &format!("dejavu-watch-{}", std::process::id()))?;
    eprintln!("watching loop closures on '{}/closures' (Ctrl-C to stop)", cfg.system.prefix);
    while client.wait(Duration::from_secs(1))? {
        for c in client.closures()? {
            println!(
                "closure: frame {} -> frame {} distance {:.5} (latency {:.2} ms from frame publish)",
                c.query_seq,
                c.match_seq,
                c.distance,
                c.sent_ns.saturating_sub(c.frame_sent_ns) as f64 / 1e6
            );
        }
        if a.acks {
            for k in client.acks()? {
                println!("ack: seq {} map_len {} flags {:#x}", k.seq, k.map_len, k.flags);
            }
        } else {
            client.acks()?;
        }
    }
    Ok(())
}
