//! `dejavu bag info FILE`: the image topics of a ROS 2 bag (MCAP) with their message types and
//! counts: what `[source] mcap` with `topic` can read. Other topics are listed by name.

use std::path::PathBuf;

use anyhow::Result;
use dejavu_ingest::bag::Bag;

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
    },
}

pub fn run(a: Args) -> Result<()> {
    match a.command {
        BagCommand::Info { file } => info(&file),
    }
}

fn info(file: &std::path::Path) -> Result<()> {
    let bag = Bag::open(file)?;
    let (images, others): (Vec<_>, Vec<_>) = bag.topics.iter().partition(|t| t.image.is_some());
    println!("bag {}: {} topics, {} image topics", file.display(), bag.topics.len(), images.len());
    if !images.is_empty() {
        let w = images.iter().map(|t| t.topic.len()).max().unwrap_or(5).max(5);
        println!("{:<w$}  {:<31}  messages", "topic", "type");
        for t in &images {
            println!("{:<w$}  {:<31}  {}", t.topic, t.schema, t.count);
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
