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
//!
//! Nothing is lost downstream either: each frame names its predecessor (`prev_seq`) and
//! generation, ingest follows the mapper's acks, and a restarted extractor or mapper, or a frame
//! the mapper refused because one before it is missing, rewinds the traversal to the frame
//! after the map's end (`resume.rs`). With `source.fps > 0` ingest still never has more frames
//! outstanding than the extractor's queue holds, so a slow or restarting extractor delays
//! frames instead of overwriting them. A finite source ends when the mapper acknowledges end of
//! stream. Images decode as strictly as `dejavu describe` (a truncated JPEG is skipped with a
//! warning and counted); what can never work (a missing source) exits with `EXIT_PERMANENT`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Parser;
use dejavu_config::Config;
use dejavu_ingest::credits::Credits;
use dejavu_protocol::frame_events::READY_FINISHED;
use dejavu_protocol::ports::{AckSubscriber, FramePublisher, IpcListener};
use dejavu_protocol::{EXIT_PERMANENT, FrameHeader, NO_SEQ, PixelFormat, Ports, now_ns};
use dejavu_telemetry::{Stage, StageHistograms};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use image::ImageDecoder;
use tracing::{info, info_span, warn};

mod folders;
mod resume;
mod strict;

use resume::{Resume, Step};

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
        // a manifest's ground truth indexes frames by number: its numbering check stays an error
        let ds = dejavu_dataset::Dataset::open(&manifest)
            .map_err(|e| permanent(format!("source.manifest {}: {e}", m.display())))?;
        // two-run: reference traversal first, then the query traversal
        let mut v = ds.references.clone();
        v.extend(ds.queries.iter().cloned());
        return Ok(v);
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

struct Outcome {
    stop: bool,
}

/// Waits on the `frames/done` listener (credits, the extractor's reset) and on `map/updates`
/// (acks) until one wakes it, a termination signal arrives or `timeout` passes.
struct Pacer<'a> {
    ws: &'a WaitSet<dejavu_protocol::Ipc>,
    done: &'a IpcListener,
    updates: &'a IpcListener,
    /// Frames outstanding, per generation (credits of another generation release nothing).
    credits: Credits,
    /// A (re)started extractor announced itself: what it held is lost, send it again.
    reset: bool,
}

impl Pacer<'_> {
    fn drain_events(&mut self) -> Result<()> {
        self.reset |= self.credits.drain(self.done).map_err(anyhow::Error::msg)?;
        let _ = self.updates.try_wait(|_| {});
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

/// While back-pressure has waited this long for a credit, a warning this often (ingest keeps
/// waiting: a restarted extractor announces itself with a reset, which releases the window).
const CREDIT_WARNING: Duration = Duration::from_secs(10);

fn run(config: &Path, resume_after: Option<u64>) -> Result<()> {
    let cfg = Config::load(config).map_err(permanent)?;
    let layout = cfg.cpu.resolved(&dejavu_sched::current_affinity()?);
    dejavu_sched::pin_process("cpu.ingest", &layout.ingest)?;
    if dejavu_ingest::stream::is_stream(&cfg) {
        let src = dejavu_ingest::stream::open(&cfg).map_err(|e| permanent(format!("{e:#}")))?;
        return dejavu_ingest::stream::run(&cfg, src, resume_after);
    }
    let images = source_images(&cfg)?;
    if images.is_empty() {
        return Err(permanent("source: no images"));
    }
    let ports = Ports::new(&cfg.endpoint(), "dejavu-ingest")?;
    let publisher = ports.frame_publisher()?;
    let ready = ports.notifier(&ports.names.frames_ready())?;
    let done = ports.listener(&ports.names.frames_done())?;
    // the mapper's acks: how far the map goes, and when to send again (woken by map/updates)
    let acks = ports.ack_subscriber()?;
    let updates = ports.listener(&ports.names.map_updates())?;
    let ws = ports.waitset()?;
    let _guard =
        ws.attach_notification(&done).map_err(|e| anyhow::anyhow!("waitset attach: {e:?}"))?;
    let _guard2 =
        ws.attach_notification(&updates).map_err(|e| anyhow::anyhow!("waitset attach: {e:?}"))?;
    let mut pacer = Pacer {
        ws: &ws,
        done: &done,
        updates: &updates,
        credits: Credits::default(),
        reset: false,
    };
    let mut hist = StageHistograms::new();
    let max_bytes = cfg.transport.max_frame_bytes();
    // seq = pass * images + index: a frame's seq is its traversal position (a skipped image
    // leaves a gap), so a restarted ingest can resume at any seq.
    let len = images.len() as u64;
    let first = resume_after.map_or(0, |s| s.saturating_add(1));
    // a new generation per ingest process: acks about an earlier one's frames are not ours
    let mut resume = Resume::new(resume_after, (now_ns() as u32) | 1);
    info!(images = images.len(), fps = cfg.source.fps, repeat = cfg.source.repeat, first_seq = first, prefix = %cfg.system.prefix, "ingest started");
    if let Some(s) = resume_after {
        info!("resuming after seq {s} (acknowledged before the restart)");
    }
    // Outstanding frames (published, not yet consumed by the extractor) before ingest waits:
    // `source.in_flight` when paced by credits; at a fixed rate at most what the extractor's
    // queue holds, so a slow or restarting extractor delays frames instead of overwriting them.
    let window = if cfg.source.fps > 0.0 {
        cfg.transport.frame_buffer.max(1) as u64
    } else {
        u64::from(cfg.source.in_flight)
    };
    let at_end = |seq: u64| {
        (cfg.source.max_frames > 0 && seq >= cfg.source.max_frames)
            || (seq / len > 0 && !cfg.source.repeat)
    };

    let period_ns = if cfg.source.fps > 0.0 { (1e9 / cfg.source.fps) as u64 } else { 0 };
    let t_start = now_ns();
    let mut seq: u64 = first;
    let mut prev_seq = resume_after.unwrap_or(NO_SEQ);
    let mut c = Counters::default();
    let mut prev_publish_ns = 0u64;
    let mut eos_sent: Option<u64> = None;
    let mut last_ack_ns = now_ns();
    let mut credit_wait = Duration::ZERO;
    let mut finished = false;
    loop {
        // acks and credits first: they may rewind the traversal
        let (step, acked) = take_acks(&acks, &mut resume)?;
        if acked {
            last_ack_ns = now_ns();
        }
        if step == Step::Done && eos_sent.is_some() {
            finished = true;
            break;
        }
        if step == Step::Rewind || std::mem::take(&mut pacer.reset) {
            let (to, prev) = resume.restart_point();
            resume.rewind();
            c.resent += seq.saturating_sub(to);
            info!(
                from_seq = to,
                was_at = seq,
                generation = resume.generation,
                "sending again from the frame after the map's end (a service restarted or a frame was lost on the way)"
            );
            (seq, prev_seq) = (to, prev);
            eos_sent = None;
            credit_wait = Duration::ZERO;
            continue;
        }
        if at_end(seq) {
            if eos_sent.is_none() {
                // The end of stream takes a place in the extractor's queue like a frame: sent on
                // top of a full queue it would overwrite the oldest frame (lost, then sent again
                // after the mapper's gap refusal), so it waits for a credit as a frame does.
                pacer.drain_events()?;
                if pacer.credits.in_flight() >= window {
                    if pacer.wait(Duration::from_millis(100))?.stop {
                        break;
                    }
                    continue;
                }
                // end of stream: the mapper acknowledges it once every frame before it is stored
                let mut eos = publisher
                    .loan_slice_uninit(0)
                    .map_err(|e| anyhow::anyhow!("loan end-of-stream frame: {e:?}"))?;
                let mut h = FrameHeader::end_of_stream(seq);
                h.prev_seq = prev_seq;
                h.generation = resume.generation;
                *eos.user_header_mut() = h;
                let eos = eos.write_from_fn(|_| 0u8);
                eos.send().map_err(|e| anyhow::anyhow!("send end-of-stream: {e:?}"))?;
                ready.notify().map_err(|e| anyhow::anyhow!("frames/ready notify: {e:?}"))?;
                pacer.credits.sent(resume.generation);
                eos_sent = Some(seq);
            }
            if now_ns().saturating_sub(last_ack_ns) > EOS_ACK_TIMEOUT.as_nanos() as u64 {
                bail!(
                    "end of stream (seq {seq}) not acknowledged: no ack from the mapper for {EOS_ACK_TIMEOUT:?}; frames after seq {:?} may not be stored",
                    resume.floor
                );
            }
            if pacer.wait(Duration::from_millis(200))?.stop {
                break;
            }
            continue;
        }
        // pacing: fixed rate (due times), and at most `window` frames outstanding
        if period_ns > 0 {
            let due = t_start + seq.saturating_sub(first) * period_ns;
            let now = now_ns();
            if now < due {
                if pacer.wait(Duration::from_nanos(due - now))?.stop {
                    break;
                }
                continue;
            }
        }
        pacer.drain_events()?;
        if pacer.credits.in_flight() >= window {
            if credit_wait >= CREDIT_WARNING {
                // Not a reason to send again: the frames are still in the extractor's queue
                // (it may wait for the mapper), and one sent on top would overwrite the oldest.
                warn!(
                    in_flight = pacer.credits.in_flight(),
                    "no credit from the extractor for {CREDIT_WARNING:?}; waiting (a restarted extractor resets the window)"
                );
                credit_wait = Duration::ZERO;
            }
            let t = now_ns();
            if pacer.wait(Duration::from_millis(100))?.stop {
                break;
            }
            credit_wait += Duration::from_nanos(now_ns() - t);
            continue;
        }
        credit_wait = Duration::ZERO;
        let index = (seq % len) as usize;
        let Some(path) = images.get(index) else { break };
        let span = info_span!("frame", seq).entered();
        let mut hdr = FrameHeader::new(seq);
        hdr.prev_seq = prev_seq;
        hdr.generation = resume.generation;
        match publish_one(&publisher, path, index, hdr, prev_publish_ns, max_bytes, &mut hist) {
            Ok(p) => {
                prev_publish_ns = p;
                ready.notify().map_err(|e| anyhow::anyhow!("frames/ready notify: {e:?}"))?;
                pacer.credits.sent(resume.generation);
                c.published += 1;
                prev_seq = seq;
            }
            Err(e) => {
                c.skipped += 1;
                warn!("skipping seq {seq} ({}): {e:#}", path.display());
            }
        }
        seq += 1;
        drop(span);
    }
    if finished {
        // every frame is stored: the extractor may go (it waits for this, not only for the end
        // of stream's ack, which may be of a generation this traversal has left)
        if let Err(e) = ready.notify_with_custom_event_id(EventId::new(READY_FINISHED)) {
            warn!("frames/ready notify (finished): {e:?}");
        }
    }
    let secs = (now_ns() - t_start) as f64 * 1e-9;
    info!(
        frames = c.published,
        next_seq = seq,
        skipped = c.skipped,
        resent = c.resent,
        rewinds = resume.rewinds,
        end_acknowledged = finished,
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

/// What ingest counts (logged at the end): frames published, images skipped (unreadable:
/// their seqs are gaps the mapper counts as `skipped`), frames sent again after a rewind.
#[derive(Default)]
struct Counters {
    published: u64,
    skipped: u64,
    resent: u64,
}

/// How long ingest waits for the mapper's end-of-stream ack with no ack at all before it fails
/// (the supervisor then restarts it after the last acknowledged frame).
const EOS_ACK_TIMEOUT: Duration = Duration::from_secs(60);

/// Takes in the acks that arrived: the strongest step they ask for, and whether any came.
fn take_acks(acks: &AckSubscriber, resume: &mut Resume) -> Result<(Step, bool)> {
    let mut step = Step::Go;
    let mut any = false;
    while let Some(a) = acks.receive().map_err(|e| anyhow::anyhow!("acks receive: {e:?}"))? {
        any = true;
        match resume.on_ack(&a) {
            Step::Go => {}
            Step::Rewind => step = Step::Rewind,
            Step::Done => {
                if step == Step::Go {
                    step = Step::Done;
                }
            }
        }
    }
    Ok((step, any))
}

/// Decodes `path` straight into a loaned sample and sends it. Returns the send() duration.
fn publish_one(
    publisher: &FramePublisher,
    path: &Path,
    index: usize,
    mut hdr: FrameHeader,
    prev_publish_ns: u64,
    max_bytes: usize,
    hist: &mut StageHistograms,
) -> Result<u64> {
    let seq = hdr.seq;
    let stamp = now_ns();
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    if let Some(why) = strict::incomplete_jpeg(&bytes) {
        bail!("{}: {why}", path.display());
    }
    let reader = image::ImageReader::new(std::io::Cursor::new(&bytes[..]))
        .with_guessed_format()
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
