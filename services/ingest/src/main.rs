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
//! end-of-stream frame; ingest then waits (bounded) for the extractor to drain and exits 0.
//!
//! A frame's seq is its traversal position (`pass * images + index`; an image that cannot be
//! read leaves a gap), so `--resume-after SEQ` restarts the traversal right after a given frame:
//! `dejavu up` uses it when it restarts a crashed ingest, with the last seq the mapper
//! acknowledged (frames published after it are sent again; the mapper drops seqs it already
//! holds, so the map gets no duplicates).

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Parser;
use dejavu_protocol::ports::{FramePublisher, IpcListener};
use dejavu_protocol::{Config, FrameHeader, PixelFormat, Ports, now_ns};
use dejavu_telemetry::{Stage, StageHistograms};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use image::ImageDecoder;
use tracing::{info, info_span, warn};

/// Event ids on `frames/done`: a consumed frame, and "the extractor (re)started with an empty queue".
pub const DONE_FRAME: usize = 1;
pub const DONE_RESET: usize = 2;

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
        Err(e) => {
            tracing::error!("{e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// The images of the configured source, in traversal order.
fn source_images(cfg: &Config) -> Result<Vec<PathBuf>> {
    if let Some(m) = &cfg.source.manifest {
        let manifest = dejavu_eval::manifest::Manifest::load(
            m,
            dejavu_eval::manifest::resolve_data_root(None).as_deref(),
        )
        .with_context(|| format!("source.manifest {}", m.display()))?;
        let ds = dejavu_eval::dataset::Dataset::open(&manifest)
            .with_context(|| format!("source.manifest {}", m.display()))?;
        // two-run: reference traversal first, then the query traversal
        let mut v = ds.references.clone();
        v.extend(ds.queries.iter().cloned());
        return Ok(v);
    }
    let mut v = Vec::new();
    for f in &cfg.source.folders {
        v.extend(
            dejavu_eval::dataset::list_images(f)
                .with_context(|| format!("source.folders entry {}", f.display()))?,
        );
    }
    Ok(v)
}

struct Outcome {
    stop: bool,
}

/// Waits on the `frames/done` listener until `pred` holds, a termination signal arrives or
/// `timeout` passes. Returns false on a termination request.
struct Pacer<'a> {
    ws: &'a WaitSet<dejavu_protocol::Ipc>,
    done: &'a IpcListener,
    in_flight: u64,
}

impl Pacer<'_> {
    fn drain_events(&mut self) -> Result<()> {
        let mut in_flight = self.in_flight;
        self.done
            .try_wait(|ev| match ev.id.as_value() {
                DONE_FRAME => in_flight = in_flight.saturating_sub(ev.count.max(1)),
                DONE_RESET => in_flight = 0,
                _ => {}
            })
            .map_err(|e| anyhow::anyhow!("frames/done listener: {e:?}"))?;
        self.in_flight = in_flight;
        Ok(())
    }

    /// One wait of at most `timeout`; false when termination was requested.
    fn wait(&mut self, timeout: Duration) -> Result<Outcome> {
        let r = self
            .ws
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
            .map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
        self.drain_events()?;
        Ok(Outcome {
            stop: matches!(r, WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt),
        })
    }
}

/// How long back-pressure waits for a credit before assuming the extractor lost its queue.
const CREDIT_TIMEOUT: Duration = Duration::from_secs(10);

fn run(config: &Path, resume_after: Option<u64>) -> Result<()> {
    let cfg = Config::load(config)?;
    let layout = cfg.cpu.resolved(&dejavu_sched::current_affinity()?);
    dejavu_sched::pin_process("cpu.ingest", &layout.ingest)?;
    let images = source_images(&cfg)?;
    if images.is_empty() {
        bail!("source: no images");
    }
    let ports = Ports::new(&cfg, "dejavu-ingest")?;
    let publisher = ports.frame_publisher()?;
    let ready = ports.notifier(&ports.names.frames_ready())?;
    let done = ports.listener(&ports.names.frames_done())?;
    let ws = ports.waitset()?;
    let _guard =
        ws.attach_notification(&done).map_err(|e| anyhow::anyhow!("waitset attach: {e:?}"))?;
    let mut pacer = Pacer { ws: &ws, done: &done, in_flight: 0 };
    let mut hist = StageHistograms::new();
    let max_bytes = cfg.transport.max_frame_bytes();
    // seq = pass * images + index: a frame's seq is its traversal position (a skipped image
    // leaves a gap), so a restarted ingest can resume at any seq.
    let len = images.len() as u64;
    let first = resume_after.map_or(0, |s| s.saturating_add(1));
    info!(images = images.len(), fps = cfg.source.fps, repeat = cfg.source.repeat, first_seq = first, prefix = %cfg.system.prefix, "ingest started");
    if let Some(s) = resume_after {
        info!("resuming after seq {s} (acknowledged before the restart)");
    }

    let period_ns = if cfg.source.fps > 0.0 { (1e9 / cfg.source.fps) as u64 } else { 0 };
    let t_start = now_ns();
    let mut seq: u64 = first;
    let mut published = 0u64;
    let mut prev_publish_ns = 0u64;
    let mut errors = 0u64;
    'outer: loop {
        if cfg.source.max_frames > 0 && seq >= cfg.source.max_frames {
            break 'outer;
        }
        if seq / len > 0 && !cfg.source.repeat {
            break 'outer;
        }
        let index = (seq % len) as usize;
        let Some(path) = images.get(index) else { break 'outer };
        // pacing: fixed rate, or back-pressure on the extractor's credits
        if period_ns > 0 {
            let due = t_start + (seq - first) * period_ns;
            loop {
                let now = now_ns();
                if now >= due {
                    break;
                }
                if pacer.wait(Duration::from_nanos(due - now))?.stop {
                    break 'outer;
                }
            }
        } else {
            pacer.drain_events()?;
            let mut waited = Duration::ZERO;
            while pacer.in_flight >= u64::from(cfg.source.in_flight) {
                if waited >= CREDIT_TIMEOUT {
                    warn!(
                        in_flight = pacer.in_flight,
                        "no credit from the extractor for {CREDIT_TIMEOUT:?}; assuming its queue was lost"
                    );
                    pacer.in_flight = 0;
                    break;
                }
                if pacer.wait(Duration::from_millis(500))?.stop {
                    break 'outer;
                }
                waited += Duration::from_millis(500);
            }
        }
        let span = info_span!("frame", seq).entered();
        match publish_one(&publisher, path, index, seq, prev_publish_ns, max_bytes, &mut hist) {
            Ok(p) => {
                prev_publish_ns = p;
                ready.notify().map_err(|e| anyhow::anyhow!("frames/ready notify: {e:?}"))?;
                pacer.in_flight += 1;
                published += 1;
            }
            Err(e) => {
                errors += 1;
                warn!("skipping seq {seq} ({}): {e:#}", path.display());
            }
        }
        seq += 1;
        drop(span);
    }
    // end of stream: tell the extractor, then give it a bounded time to drain
    let mut eos = publisher
        .loan_slice_uninit(0)
        .map_err(|e| anyhow::anyhow!("loan end-of-stream frame: {e:?}"))?;
    *eos.user_header_mut() = FrameHeader::end_of_stream(seq);
    let eos = eos.write_from_fn(|_| 0u8);
    eos.send().map_err(|e| anyhow::anyhow!("send end-of-stream: {e:?}"))?;
    ready.notify().map_err(|e| anyhow::anyhow!("frames/ready notify: {e:?}"))?;
    pacer.in_flight += 1;
    let deadline = now_ns() + 60_000_000_000;
    while pacer.in_flight > 0 && now_ns() < deadline {
        if pacer.wait(Duration::from_millis(200))?.stop {
            break;
        }
    }
    let secs = (now_ns() - t_start) as f64 * 1e-9;
    info!(
        frames = published,
        next_seq = seq,
        errors,
        seconds = format!("{secs:.2}"),
        "ingest done"
    );
    for s in hist.summaries() {
        info!(
            stage = s.stage().map_or("?", |s| s.name()),
            count = s.count,
            p50_us = s.p50_ns as f64 / 1e3,
            p99_us = s.p99_ns as f64 / 1e3,
            "latency"
        );
    }
    Ok(())
}

/// Decodes `path` straight into a loaned sample and sends it. Returns the send() duration.
fn publish_one(
    publisher: &FramePublisher,
    path: &Path,
    index: usize,
    seq: u64,
    prev_publish_ns: u64,
    max_bytes: usize,
    hist: &mut StageHistograms,
) -> Result<u64> {
    let stamp = now_ns();
    let reader = image::ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .with_context(|| format!("{}: cannot open", path.display()))?;
    let decoder = reader
        .into_decoder()
        .with_context(|| format!("{}: not a readable image", path.display()))?;
    let (w, h) = decoder.dimensions();
    let color = decoder.color_type();
    let format = match color {
        image::ColorType::L8 => Some(PixelFormat::Gray8),
        image::ColorType::Rgb8 => Some(PixelFormat::Rgb8),
        _ => None,
    };
    let channels = format.map_or(3, PixelFormat::channels);
    let n = (w as usize)
        .checked_mul(h as usize)
        .and_then(|p| p.checked_mul(channels))
        .unwrap_or(usize::MAX);
    if n == 0 || n > max_bytes {
        bail!(
            "{}: {w}x{h} ({color:?}) needs {n} bytes, more than the {max_bytes}-byte frame limit (transport.max_frame_width/height)",
            path.display()
        );
    }
    let mut sample =
        publisher.loan_slice_uninit(n).map_err(|e| anyhow::anyhow!("loan {n} bytes: {e:?}"))?;
    let mut hdr = FrameHeader::new(seq);
    hdr.width = w;
    hdr.height = h;
    hdr.source_index = index as u32;
    hdr.stamp_ns = stamp;
    hdr.prev_publish_ns = prev_publish_ns;
    // The decoder needs initialised bytes; zeroing is a memset of the sample, not a copy.
    *sample.user_header_mut() = hdr;
    let mut sample = sample.write_from_fn(|_| 0u8);
    match format {
        Some(f) => {
            sample.user_header_mut().pixel_format = f.code();
            decoder
                .read_image(sample.payload_mut())
                .with_context(|| format!("{}: decode", path.display()))?;
        }
        None => {
            // Uncommon colour types (16-bit, alpha, palette): convert, which needs one copy.
            let img = image::DynamicImage::from_decoder(decoder)
                .with_context(|| format!("{}: decode", path.display()))?
                .to_rgb8();
            sample.user_header_mut().pixel_format = PixelFormat::Rgb8.code();
            let dst = sample.payload_mut();
            let src = img.as_raw();
            if dst.len() != src.len() {
                bail!(
                    "{}: converted image has {} bytes, expected {}",
                    path.display(),
                    src.len(),
                    dst.len()
                );
            }
            dst.copy_from_slice(src);
        }
    }
    let decoded = now_ns();
    hist.record_ns(Stage::Decode, decoded - stamp);
    sample.user_header_mut().decode_ns = decoded - stamp;
    let t0 = now_ns();
    sample.user_header_mut().sent_ns = t0;
    sample.send().map_err(|e| anyhow::anyhow!("send frame {seq}: {e:?}"))?;
    let publish = now_ns() - t0;
    hist.record_ns(Stage::FramePublish, publish);
    Ok(publish)
}
