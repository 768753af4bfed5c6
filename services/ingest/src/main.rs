//! # dejavu-ingest
//!
//! Camera-ingest process: reads an image folder (file-name order) or a dataset manifest's
//! traversal and publishes each frame into a loaned iceoryx2 shared-memory sample.
//!
//! Each image is decoded straight into the loaned sample (the decoder writes into the shared
//! memory; no intermediate frame buffer), stamped and sent, and the extractor is woken through
//! the `frames/ready` event. Pacing is either a fixed rate (`source.fps`) or back-pressure: at
//! most `source.in_flight` frames are outstanding, and ingest sleeps on the `frames/done` event
//! until the extractor hands a credit back. No wait is a busy loop. A finite source ends with an
//! end-of-stream frame; once the mapper acknowledges it, ingest tells the extractor it is
//! finished, waits until the extractor leaves (a restarted one is told again) and exits 0.
//! Stopped by SIGINT/SIGTERM before that, it exits `EXIT_STOPPED`: its work is not done, and
//! the supervisor restarts it.
//!
//! A frame's seq is its traversal position (`pass * images + index`; an image that cannot be
//! read leaves a gap), so `--resume-after SEQ` restarts the traversal right after a given frame:
//! `dejavu up` uses it when it restarts a crashed ingest, with the last seq the mapper
//! acknowledged (frames published after it are sent again; the mapper drops seqs it already
//! holds, so the map gets no duplicates).
//!
//! Nothing is lost downstream either: each frame names its predecessor (`prev_seq`) and
//! generation, ingest follows the mapper's acks, and a restarted extractor or mapper, or a frame
//! the mapper refused because one before it is missing, rewinds the traversal to the frame
//! after the map's end (`traversal.rs`, `resume.rs`); a ROS 2 bag is read the same way
//! (`bag_source.rs`). With `source.fps > 0` ingest still never has more frames
//! outstanding than the extractor's queue holds, so a slow or restarting extractor delays
//! frames instead of overwriting them. A finite source ends when the mapper acknowledges end of
//! stream. Images decode as strictly as `dejavu describe` (a truncated JPEG is skipped with a
//! warning and counted); what can never work (a missing source) exits with `EXIT_PERMANENT`.

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::Parser;
use dejavu_config::{Config, TraversalPart};
use dejavu_ingest::bag_source::BagSource;
use dejavu_ingest::images::Images;
use dejavu_ingest::traversal;
use dejavu_protocol::{EXIT_PERMANENT, EXIT_STOPPED};
use dejavu_telemetry::error_chain;
use tracing::{info, warn};

mod folders;

#[derive(Parser)]
#[command(
    name = "dejavu-ingest",
    version,
    about = "Publish frames from an image folder or dataset into iceoryx2 shared memory"
)]
struct Args {
    /// Pipeline configuration (TOML).
    #[arg(long)]
    config: PathBuf,
    /// Resume after this seq instead of starting at 0 (`dejavu up` passes the last seq the mapper
    /// acknowledged when it restarts a crashed ingest). Seqs are traversal positions, so the
    /// frame after it is the same image as in the first run.
    #[arg(long)]
    resume_after: Option<u64>,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    if let Err(e) = dejavu_telemetry::init_tracing("ingest") {
        eprintln!("[ingest] warning: {e}");
    }
    match run(&args.config, args.resume_after) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) if e.downcast_ref::<dejavu_ingest::link::Stopped>().is_some() => {
            tracing::info!("{e}");
            std::process::ExitCode::from(EXIT_STOPPED)
        }
        Err(e) => {
            tracing::error!("{}", error_chain(e.as_ref()));
            if e.downcast_ref::<Permanent>().is_some() {
                std::process::ExitCode::from(EXIT_PERMANENT)
            } else {
                std::process::ExitCode::FAILURE
            }
        }
    }
}

/// An error no restart can fix (a missing source): exit status `EXIT_PERMANENT`.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct Permanent(String);

fn permanent(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::Error::new(Permanent(e.to_string()))
}

/// The images of the configured source, in traversal order.
fn source_images(cfg: &Config) -> Result<Vec<PathBuf>> {
    if let Some(m) = &cfg.source.manifest {
        let manifest =
            dejavu_dataset::Manifest::load(m, dejavu_dataset::resolve_data_root(None).as_deref())
                .map_err(|e| permanent(format!("source.manifest {}: {e}", m.display())))?;
        if cfg.source.traversal != TraversalPart::All
            && matches!(manifest.layout, dejavu_dataset::manifest::Layout::SingleRun { .. })
        {
            return Err(permanent(format!(
                "source.traversal = {:?}: manifest {} is single-run (one traversal: give \"all\")",
                cfg.source.traversal.name(),
                m.display()
            )));
        }
        // a manifest's ground truth indexes frames by number: its numbering check stays an error
        let ds = dejavu_dataset::Dataset::open(&manifest)
            .map_err(|e| permanent(format!("source.manifest {}: {e}", m.display())))?;
        return Ok(match cfg.source.traversal {
            // two-run: reference traversal first, then the query traversal
            TraversalPart::All => ds.references.iter().chain(&ds.queries).cloned().collect(),
            TraversalPart::Reference => ds.references,
            TraversalPart::Query => ds.queries,
        });
    }
    let mut v = Vec::new();
    for f in &cfg.source.folders {
        let (files, warnings) = folders::list(f)
            .map_err(|e| permanent(format!("source.folders entry {}: {e}", f.display())))?;
        for w in warnings {
            warn!("source.folders entry {}: {w}", f.display());
        }
        v.extend(files);
    }
    Ok(v)
}

fn run(config: &Path, resume_after: Option<u64>) -> Result<()> {
    let cfg = Config::load(config).map_err(permanent)?;
    let layout = cfg.cpu.resolved(&dejavu_sched::current_affinity()?);
    dejavu_sched::pin_process("cpu.ingest", &layout.ingest)?;
    if dejavu_ingest::stream::is_stream(&cfg) {
        let src =
            dejavu_ingest::stream::open(&cfg).map_err(|e| permanent(error_chain(e.as_ref())))?;
        return dejavu_ingest::stream::run(&cfg, src, resume_after);
    }
    if let Some(file) = &cfg.source.mcap {
        let mut bag =
            BagSource::open(&cfg, file).map_err(|e| permanent(error_chain(e.as_ref())))?;
        return traversal::run(&cfg, &mut bag, resume_after);
    }
    let images = source_images(&cfg)?;
    if images.is_empty() {
        return Err(permanent("source: no images"));
    }
    info!(images = images.len(), "image source");
    traversal::run(&cfg, &mut Images::new(images, cfg.source.repeat), resume_after)
}
