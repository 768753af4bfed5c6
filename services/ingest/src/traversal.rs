//! The traversal of a source that can be read again (image folders, a manifest, a ROS 2 bag),
//! exactly once downstream. A frame's seq is its traversal position (an unreadable frame leaves
//! a gap), so `--resume-after SEQ` restarts right after a given frame. Each frame names its
//! predecessor (`prev_seq`) and generation; ingest follows the mapper's acks, and a restarted
//! extractor (its reset on `frames/done`), a restarted mapper (an `ACK_RESET` ack) or a frame the
//! mapper refused because one before it is missing (an `ACK_GAP` ack of the current generation)
//! rewinds the traversal to the frame after the map's end ([`crate::resume`]). Pacing: at most
//! `source.in_flight` frames outstanding (credits), or `source.fps` with at most what the
//! extractor's queue holds outstanding, so a slow or restarting extractor delays frames instead
//! of overwriting them. The traversal ends when the mapper acknowledges its end of stream; then
//! ingest tells the extractor it is finished and stays until the extractor leaves
//! ([`Link::finished`]).

use std::time::Duration;

use anyhow::{Result, anyhow, bail};
use dejavu_config::Config;
use dejavu_protocol::ports::AckSubscriber;
use dejavu_protocol::{NO_SEQ, Ports, now_ns};
use dejavu_telemetry::error_chain;
use tracing::{info, info_span, warn};

use crate::link::{Frame, Link, Stopped};
use crate::resume::{Resume, Step};

/// A source whose frames can be read again by seq.
pub trait Source {
    /// Frame `seq`: `Ok(None)` past the source's end, `Ok(Some(Err))` a frame that cannot be
    /// read (skipped with a warning: its seq is a gap the mapper counts as skipped), `Err` when
    /// the source cannot go on. Seqs are asked in increasing order, except after a rewind.
    fn frame(&mut self, seq: u64) -> Result<Option<Result<Frame<'_>>>>;

    /// Where frame `seq` comes from (a file, a bag message), for a warning about it.
    fn describe(&self, seq: u64) -> String;
}

/// While back-pressure has waited this long for a credit, a warning this often (ingest keeps
/// waiting: a restarted extractor announces itself with a reset, which releases the window).
const CREDIT_WARNING: Duration = Duration::from_secs(10);

/// How long ingest waits for the mapper's end-of-stream ack with no ack at all before it fails
/// (the supervisor then restarts it after the last acknowledged frame).
const EOS_ACK_TIMEOUT: Duration = Duration::from_secs(60);

/// What ingest counts (logged at the end): images skipped (unreadable: their seqs are gaps the
/// mapper counts as `skipped`), frames sent again after a rewind.
#[derive(Default)]
struct Counters {
    skipped: u64,
    resent: u64,
}

/// Publishes `source` from the frame after `resume_after` (from 0 without) until the mapper
/// acknowledges its end (or `source.max_frames`), or a termination request.
pub fn run(cfg: &Config, source: &mut dyn Source, resume_after: Option<u64>) -> Result<()> {
    let ports = Ports::new(&cfg.endpoint(), "dejavu-ingest")?;
    let publisher = ports.frame_publisher()?;
    let ready = ports.notifier(&ports.names.frames_ready())?;
    let done = ports.listener(&ports.names.frames_done())?;
    // the mapper's acks: how far the map goes, and when to send again (woken by map/updates)
    let acks = ports.ack_subscriber()?;
    let updates = ports.listener(&ports.names.map_updates())?;
    let ws = ports.waitset()?;
    let _guard = ws.attach_notification(&done).map_err(|e| anyhow!("waitset attach: {e:?}"))?;
    let _guard2 = ws.attach_notification(&updates).map_err(|e| anyhow!("waitset attach: {e:?}"))?;
    let mut link = Link::new(&publisher, &ready, &done, &ws, cfg.transport.max_frame_bytes());
    link.updates = Some(&updates);
    let first = resume_after.map_or(0, |s| s.saturating_add(1));
    // a new generation per ingest process: acks about an earlier one's frames are not ours
    let mut resume = Resume::new(resume_after, (now_ns() as u32) | 1);
    link.generation = resume.generation;
    info!(fps = cfg.source.fps, repeat = cfg.source.repeat, first_seq = first, prefix = %cfg.system.prefix, "ingest started");
    if let Some(s) = resume_after {
        info!("resuming after seq {s} (acknowledged before the restart)");
    }
    let window = Link::window(cfg);
    let max_frames = cfg.source.max_frames;
    let period_ns = if cfg.source.fps > 0.0 { (1e9 / cfg.source.fps) as u64 } else { 0 };
    let t_start = now_ns();
    let mut seq: u64 = first;
    let mut prev_seq = resume_after.unwrap_or(NO_SEQ);
    let mut c = Counters::default();
    // the source has no frame `seq` (its end or max_frames), and the end of stream sent (seq)
    let mut ended = false;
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
        if step == Step::Rewind || std::mem::take(&mut link.reset) {
            let (to, prev) = resume.restart_point();
            resume.rewind();
            link.generation = resume.generation;
            c.resent += seq.saturating_sub(to);
            info!(
                from_seq = to,
                was_at = seq,
                generation = resume.generation,
                "sending again from the frame after the map's end (a service restarted or a frame was lost on the way)"
            );
            (seq, prev_seq) = (to, prev);
            (ended, eos_sent) = (false, None);
            credit_wait = Duration::ZERO;
            continue;
        }
        ended |= max_frames > 0 && seq >= max_frames;
        if ended {
            if eos_sent.is_none() {
                // The end of stream takes a place in the extractor's queue like a frame: sent on
                // top of a full queue it would overwrite the oldest frame (lost, then sent again
                // after the mapper's gap refusal), so it waits for a credit as a frame does.
                link.drain()?;
                if link.credits.in_flight() >= window {
                    if link.wait(Duration::from_millis(100))? {
                        break;
                    }
                    continue;
                }
                // the mapper acknowledges it once every frame before it is stored
                link.send_end_of_stream(seq, prev_seq)?;
                eos_sent = Some(seq);
            }
            if now_ns().saturating_sub(last_ack_ns) > EOS_ACK_TIMEOUT.as_nanos() as u64 {
                bail!(
                    "end of stream (seq {seq}) not acknowledged: no ack from the mapper for {EOS_ACK_TIMEOUT:?}; frames after seq {:?} may not be stored",
                    resume.floor
                );
            }
            if link.wait(Duration::from_millis(200))? {
                break;
            }
            continue;
        }
        // pacing: fixed rate (due times), and at most `window` frames outstanding
        if period_ns > 0 {
            let due = t_start + seq.saturating_sub(first) * period_ns;
            let now = now_ns();
            if now < due {
                if link.wait(Duration::from_nanos(due - now))? {
                    break;
                }
                continue;
            }
        }
        link.drain()?;
        if link.credits.in_flight() >= window {
            if credit_wait >= CREDIT_WARNING {
                // Not a reason to send again: the frames are still in the extractor's queue
                // (it may wait for the mapper), and one sent on top would overwrite the oldest.
                warn!(
                    in_flight = link.credits.in_flight(),
                    "no credit from the extractor for {CREDIT_WARNING:?}; waiting (a restarted extractor resets the window)"
                );
                credit_wait = Duration::ZERO;
            }
            let t = now_ns();
            if link.wait(Duration::from_millis(100))? {
                break;
            }
            credit_wait += Duration::from_nanos(now_ns() - t);
            continue;
        }
        credit_wait = Duration::ZERO;
        let span = info_span!("frame", seq).entered();
        let read_ns = now_ns();
        let sent = match source.frame(seq)? {
            None => {
                ended = true;
                continue;
            }
            Some(frame) => frame.and_then(|f| link.publish_after(seq, prev_seq, read_ns, f)),
        };
        match sent {
            Ok(()) => prev_seq = seq,
            Err(e) => {
                c.skipped += 1;
                warn!("skipping seq {seq} ({}): {}", source.describe(seq), error_chain(e.as_ref()));
            }
        }
        seq += 1;
        drop(span);
    }
    if finished {
        // every frame is stored: the extractor may go (it waits for this, not only for the end
        // of stream's ack, which may be of a generation this traversal has left)
        link.finished()?;
    }
    let secs = (now_ns() - t_start) as f64 * 1e-9;
    info!(
        frames = link.published,
        next_seq = seq,
        skipped = c.skipped,
        resent = c.resent,
        rewinds = resume.rewinds,
        end_acknowledged = finished,
        seconds = format!("{secs:.2}"),
        "ingest done"
    );
    link.log_latency();
    if finished { Ok(()) } else { Err(Stopped { next_seq: seq }.into()) }
}

/// Takes in the acks that arrived: the strongest step they ask for, and whether any came.
fn take_acks(acks: &AckSubscriber, resume: &mut Resume) -> Result<(Step, bool)> {
    let mut step = Step::Go;
    let mut any = false;
    while let Some(a) = acks.receive().map_err(|e| anyhow!("acks receive: {e:?}"))? {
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
