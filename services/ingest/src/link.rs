//! The ingest end of the frame link: pacing on the extractor's credits (`frames/done`) or a
//! fixed rate, one frame written straight into a loaned shared-memory sample and sent, the
//! end-of-stream frame, and the end of ingest's work. The rewinding traversal
//! ([`crate::traversal`]: folders, manifests, bags) and the live GStreamer source publish
//! through it. Frames carry the link's `generation` (0 for a live source, which does not
//! rewind), and credits are counted per generation as [`Credits`] does.
//!
//! When ingest is finished it tells the extractor (`READY_FINISHED` on `frames/ready`) and stays
//! until the extractor answers that it is leaving (`DONE_LEAVING` on `frames/done`): an
//! extractor killed and restarted after ingest's last frame announces itself with a reset and
//! is told again, so it never waits for frames that were all sent and stored.

use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use dejavu_protocol::frame_events::READY_FINISHED;
use dejavu_protocol::ports::{FramePublisher, IpcListener, IpcNotifier};
use dejavu_protocol::{FrameHeader, Ipc, NO_SEQ, PixelFormat, now_ns};
use dejavu_telemetry::{Stage, StageHistograms};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use tracing::{info, warn};

use crate::credits::Credits;

/// While back-pressure has waited this long for a credit, a warning this often (a restarted
/// extractor resets the window).
const CREDIT_WARNING: Duration = Duration::from_secs(10);

/// Writes a frame's pixels into the loaned sample's payload.
pub type PixelWriter<'a> = Box<dyn FnOnce(&mut [u8]) -> Result<()> + 'a>;

/// One frame to publish: size, format, stamp, and the writer of its pixels (called once, on
/// the loaned sample's payload of `width * height * channels` bytes).
pub struct Frame<'a> {
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    /// The frame's timestamp (ns): the bag message's header stamp, or the buffer's PTS on the
    /// monotonic clock.
    pub stamp_ns: u64,
    pub source_index: u32,
    pub write: PixelWriter<'a>,
}

/// The publisher, its events and the pacing state.
pub struct Link<'a> {
    pub publisher: &'a FramePublisher,
    pub ready: &'a IpcNotifier,
    pub done: &'a IpcListener,
    pub ws: &'a WaitSet<Ipc>,
    /// `map/updates` when the waitset also waits for the mapper's acks (drained on each wake).
    pub updates: Option<&'a IpcListener>,
    pub max_bytes: usize,
    /// Frames outstanding (published, not yet taken by the extractor).
    pub credits: Credits,
    /// The generation frames are sent with.
    pub generation: u32,
    /// A (re)started extractor announced itself since the caller last took this.
    pub reset: bool,
    /// The extractor said it is leaving (it has ingest's end and the mapper's last ack).
    pub leaving: bool,
    pub published: u64,
    prev_publish_ns: u64,
    pub hist: StageHistograms,
}

impl<'a> Link<'a> {
    pub fn new(
        publisher: &'a FramePublisher,
        ready: &'a IpcNotifier,
        done: &'a IpcListener,
        ws: &'a WaitSet<Ipc>,
        max_bytes: usize,
    ) -> Self {
        Self {
            publisher,
            ready,
            done,
            ws,
            updates: None,
            max_bytes,
            credits: Credits::default(),
            generation: 0,
            reset: false,
            leaving: false,
            published: 0,
            prev_publish_ns: 0,
            hist: StageHistograms::new(),
        }
    }

    /// Takes the credits, resets and the extractor's leaving handed back so far (and the
    /// `map/updates` wake-ups).
    pub fn drain(&mut self) -> Result<()> {
        let ev = self.credits.drain(self.done).map_err(anyhow::Error::msg)?;
        self.reset |= ev.reset;
        self.leaving |= ev.leaving;
        if let Some(u) = self.updates {
            u.try_wait(|_| {}).map_err(|e| anyhow!("map/updates listener: {e:?}"))?;
        }
        Ok(())
    }

    /// One wait of at most `timeout` for credits; true when termination was requested.
    pub fn wait(&mut self, timeout: Duration) -> Result<bool> {
        let r = self
            .ws
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
            .map_err(|e| anyhow!("waitset: {e:?}"))?;
        self.drain()?;
        // SIGINT and SIGTERM come as a termination request (the waitset handles them); an
        // interrupted wait (any other signal: a stopped and continued process) is no stop
        Ok(r == WaitSetRunResult::TerminationRequest)
    }

    /// Waits until fewer than `limit` frames are outstanding; true on a termination request.
    pub fn wait_credit(&mut self, limit: u64) -> Result<bool> {
        self.drain()?;
        let mut waited = Duration::ZERO;
        while self.credits.in_flight() >= limit {
            if waited >= CREDIT_WARNING {
                warn!(
                    in_flight = self.credits.in_flight(),
                    "no credit from the extractor for {CREDIT_WARNING:?}; waiting (a restarted extractor resets the window)"
                );
                waited = Duration::ZERO;
            }
            if self.wait(Duration::from_millis(500))? {
                return Ok(true);
            }
            waited += Duration::from_millis(500);
        }
        Ok(false)
    }

    /// Waits until `due` (monotonic ns); true on a termination request.
    pub fn wait_until(&mut self, due: u64) -> Result<bool> {
        loop {
            let now = now_ns();
            if now >= due {
                return Ok(false);
            }
            if self.wait(Duration::from_nanos(due - now))? {
                return Ok(true);
            }
        }
    }

    /// Loans a sample for `frame`, has its pixels written into it and sends it as `seq`, the
    /// first of a traversal (a live source's frames name no predecessor).
    /// `read_ns`: when reading the frame began (decode time runs from there).
    pub fn publish(&mut self, seq: u64, read_ns: u64, frame: Frame<'_>) -> Result<()> {
        self.publish_after(seq, NO_SEQ, read_ns, frame)
    }

    /// [`Link::publish`] for a frame that names its predecessor `prev_seq` (the seq published
    /// before it in the traversal), with the link's generation.
    pub fn publish_after(
        &mut self,
        seq: u64,
        prev_seq: u64,
        read_ns: u64,
        frame: Frame<'_>,
    ) -> Result<()> {
        let (w, h) = (frame.width, frame.height);
        let n = (w as usize)
            .checked_mul(h as usize)
            .and_then(|p| p.checked_mul(frame.format.channels()))
            .unwrap_or(usize::MAX);
        if n == 0 || n > self.max_bytes {
            bail!(
                "{w}x{h} {} needs {n} bytes, more than the {}-byte frame limit (transport.max_frame_width/height)",
                frame.format.name(),
                self.max_bytes
            );
        }
        let mut sample =
            self.publisher.loan_slice_uninit(n).map_err(|e| anyhow!("loan {n} bytes: {e:?}"))?;
        let mut hdr = FrameHeader::new(seq);
        hdr.prev_seq = prev_seq;
        hdr.generation = self.generation;
        hdr.width = w;
        hdr.height = h;
        hdr.pixel_format = frame.format.code();
        hdr.source_index = frame.source_index;
        hdr.stamp_ns = frame.stamp_ns;
        hdr.prev_publish_ns = self.prev_publish_ns;
        *sample.user_header_mut() = hdr;
        // The writers need initialised bytes; zeroing is a memset of the sample, not a copy.
        let mut sample = sample.write_from_fn(|_| 0u8);
        (frame.write)(sample.payload_mut()).context("pixels")?;
        let decoded = now_ns();
        let decode = decoded.saturating_sub(read_ns);
        self.hist.record_ns(Stage::Decode, decode);
        sample.user_header_mut().decode_ns = decode;
        let t0 = now_ns();
        sample.user_header_mut().sent_ns = t0;
        sample.send().map_err(|e| anyhow!("send frame {seq}: {e:?}"))?;
        self.prev_publish_ns = now_ns() - t0;
        self.hist.record_ns(Stage::FramePublish, self.prev_publish_ns);
        self.ready.notify().map_err(|e| anyhow!("frames/ready notify: {e:?}"))?;
        self.credits.sent(self.generation);
        self.published += 1;
        Ok(())
    }

    /// Sends the end-of-stream frame `seq` (the next seq) after `prev_seq`, with the link's
    /// generation. It takes a place in the extractor's queue like a frame: the caller waits for
    /// a credit first.
    pub fn send_end_of_stream(&mut self, seq: u64, prev_seq: u64) -> Result<()> {
        let mut eos = self
            .publisher
            .loan_slice_uninit(0)
            .map_err(|e| anyhow!("loan end-of-stream frame: {e:?}"))?;
        let mut h = FrameHeader::end_of_stream(seq);
        h.prev_seq = prev_seq;
        h.generation = self.generation;
        *eos.user_header_mut() = h;
        let eos = eos.write_from_fn(|_| 0u8);
        eos.send().map_err(|e| anyhow!("send end-of-stream: {e:?}"))?;
        self.ready.notify().map_err(|e| anyhow!("frames/ready notify: {e:?}"))?;
        self.credits.sent(self.generation);
        Ok(())
    }

    /// Ingest's work is done: tells the extractor (`READY_FINISHED`) and waits until it says it
    /// is leaving. An extractor (re)started meanwhile announces itself with a reset and is told
    /// again (it forwarded nothing, so it leaves at once). Returns on a termination request too.
    pub fn finished(&mut self) -> Result<()> {
        let tell = |link: &Self| {
            if let Err(e) = link.ready.notify_with_custom_event_id(EventId::new(READY_FINISHED)) {
                warn!("frames/ready notify (finished): {e:?}");
            }
        };
        self.drain()?;
        self.reset = false;
        tell(self);
        let mut waited = Duration::ZERO;
        while !self.leaving {
            if std::mem::take(&mut self.reset) {
                info!(
                    "a (re)started extractor announced itself: telling it that ingest is finished"
                );
                tell(self);
            }
            if waited >= CREDIT_WARNING {
                warn!(
                    "finished; the extractor has not said it is leaving for {CREDIT_WARNING:?}; waiting (a restarted one is told again)"
                );
                waited = Duration::ZERO;
            }
            if self.wait(Duration::from_millis(500))? {
                return Ok(());
            }
            waited += Duration::from_millis(500);
        }
        Ok(())
    }

    /// At most this many frames outstanding: `source.in_flight` when paced by credits; at a
    /// fixed rate what the extractor's queue holds (a frame sent on top would overwrite the
    /// oldest).
    pub fn window(cfg: &dejavu_config::Config) -> u64 {
        if cfg.source.fps > 0.0 {
            cfg.transport.frame_buffer.max(1) as u64
        } else {
            u64::from(cfg.source.in_flight)
        }
    }

    /// A live source's end: sends the end-of-stream frame (`seq`: the next seq) once fewer than
    /// `window` frames are outstanding (it takes a place in the extractor's queue like a frame),
    /// waits (bounded) for the drain, then [`Link::finished`]. False: a termination request
    /// came before the extractor was told that ingest is finished.
    pub fn finish(&mut self, seq: u64, window: u64) -> Result<bool> {
        if self.wait_credit(window)? {
            return Ok(false);
        }
        self.send_end_of_stream(seq, NO_SEQ)?;
        let deadline = now_ns() + 60_000_000_000;
        while self.credits.in_flight() > 0 && now_ns() < deadline {
            if self.wait(Duration::from_millis(200))? {
                return Ok(false);
            }
        }
        // the extractor leaves once it has the mapper's ack of the end of stream and this
        self.finished()?;
        self.log_latency();
        Ok(true)
    }

    /// The decode and publish latency summaries, one log line per stage.
    pub fn log_latency(&self) {
        for s in self.hist.summaries() {
            info!(
                stage = s.stage().map_or("?", |s| s.name()),
                count = s.count,
                p50_us = s.p50_ns as f64 / 1e3,
                p99_us = s.p99_ns as f64 / 1e3,
                "latency"
            );
        }
    }
}

/// Stopped by a termination request before its work was done (a traversal: before the mapper
/// acknowledged its end; a live pipeline: before the extractor was told that ingest is
/// finished): ingest exits `EXIT_STOPPED`, not 0, so that the supervisor restarts it (0 would
/// say that every frame is stored and the extractor may go).
#[derive(Debug, thiserror::Error)]
#[error("stopped by a termination request before the end of the source (next seq {next_seq})")]
pub struct Stopped {
    /// The seq it would have sent next.
    pub next_seq: u64,
}
