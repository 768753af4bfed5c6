//! `dejavu bag info FILE`: the image topics of a ROS 2 bag (MCAP) with their message types and
//! counts: what `[source] mcap` with `topic` can read. Other topics are listed by name.

use std::path::PathBuf;

use anyhow::{Context, Result};
use dejavu_index::stamp_gaps;
use dejavu_ingest::bag::{Bag, TopicInfo};
use dejavu_ingest::ros::header_stamp;

#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub command: BagCommand,
}

#[derive(clap::Subcommand)]
pub enum BagCommand {
    /// List the bag's image topics (sensor_msgs/msg/Image, CompressedImage) with message counts.
    Info {
        /// The bag (an MCAP file).
        file: PathBuf,
        /// Also read every image message's header stamp: each topic's median period and the
        /// frames its stamps say the recording lost (what `mapper.frame_gaps = "stamps"` tells
        /// the sequence matcher). Reads the whole bag.
        #[arg(long)]
        stamps: bool,
    },
}

pub fn run(a: Args) -> Result<()> {
    match a.command {
        BagCommand::Info { file, stamps } => info(&file, stamps),
    }
}

fn info(file: &std::path::Path, stamps: bool) -> Result<()> {
    let bag = Bag::open(file)?;
    let (images, others): (Vec<_>, Vec<_>) = bag.topics.iter().partition(|t| t.image.is_some());
    println!("bag {}: {} topics, {} image topics", file.display(), bag.topics.len(), images.len());
    if !images.is_empty() {
        let w = images.iter().map(|t| t.topic.len()).max().unwrap_or(5).max(5);
        let more = if stamps { "  stamp period  missing" } else { "" };
        println!("{:<w$}  {:<31}  messages{more}", "topic", "type");
        for t in &images {
            let gaps = if stamps { stamp_columns(&bag, t)? } else { String::new() };
            println!("{:<w$}  {:<31}  {:>8}{gaps}", t.topic, t.schema, t.count);
        }
    }
    if !others.is_empty() {
        let names: Vec<String> = others
            .iter()
            .map(|t| {
                let ty = if t.schema.is_empty() { "no schema" } else { &t.schema };
                format!("{} ({ty}, {}, {} messages)", t.topic, t.encoding, t.count)
            })
            .collect();
        println!("not images: {}", names.join(", "));
    }
    Ok(())
}

/// A topic's stamp period and the frames its header stamps say were lost, as columns.
fn stamp_columns(bag: &Bag, topic: &TopicInfo) -> Result<String> {
    // the summary's count is the file's word, not a size to allocate
    let mut stamps = Vec::new();
    for m in bag.frames(topic)? {
        let m = m?;
        let stamp = header_stamp(&m.data).with_context(|| {
            format!("{}: topic {} message {}", bag.path.display(), topic.topic, m.index)
        })?;
        stamps.push(stamp);
    }
    let g = stamp_gaps(&stamps);
    let period = g.period_ns.map_or("-".to_owned(), |p| format!("{:.1} ms", p as f64 / 1e6));
    Ok(format!("  {period:>12}  {:>7}", g.missing))
}
