//! The ingest end of the frame link, for the stream sources (bag, GStreamer): pacing on the
//! extractor's credits (`frames/done`) or a fixed rate, one frame written straight into a
//! loaned shared-memory sample and sent, and the end-of-stream frame with a bounded drain.
//! The folder source in `main.rs` paces the same way. Frames carry generation 0 (a stream
//! source does not rewind), and credits are counted as [`Credits`] does.

use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use dejavu_protocol::frame_events::READY_FINISHED;
use dejavu_protocol::ports::{FramePublisher, IpcListener, IpcNotifier};
use dejavu_protocol::{FrameHeader, Ipc, PixelFormat, now_ns};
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
    pub max_bytes: usize,
    /// Frames outstanding (published, not yet taken by the extractor).
    pub credits: Credits,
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
            max_bytes,
            credits: Credits::default(),
            published: 0,
            prev_publish_ns: 0,
            hist: StageHistograms::new(),
        }
    }

    /// Takes the credits handed back so far.
    pub fn drain(&mut self) -> Result<()> {
        self.credits.drain(self.done).map_err(anyhow::Error::msg)?;
        Ok(())
    }

    /// One wait of at most `timeout` for credits; true when termination was requested.
    pub fn wait(&mut self, timeout: Duration) -> Result<bool> {
        let r = self
            .ws
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
            .map_err(|e| anyhow!("waitset: {e:?}"))?;
        self.drain()?;
        Ok(matches!(r, WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt))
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

    /// Loans a sample for `frame`, has its pixels written into it and sends it as `seq`.
    /// `read_ns`: when reading the frame began (decode time runs from there).
    pub fn publish(&mut self, seq: u64, read_ns: u64, frame: Frame<'_>) -> Result<()> {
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
        self.credits.sent(0);
        self.published += 1;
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

    /// Sends the end-of-stream frame (`seq`: the next seq) once fewer than `window` frames are
    /// outstanding (it takes a place in the extractor's queue like a frame), and waits (bounded)
    /// for the drain.
    pub fn finish(&mut self, seq: u64, window: u64) -> Result<()> {
        if self.wait_credit(window)? {
            return Ok(());
        }
        let mut eos = self
            .publisher
            .loan_slice_uninit(0)
            .map_err(|e| anyhow!("loan end-of-stream frame: {e:?}"))?;
        *eos.user_header_mut() = FrameHeader::end_of_stream(seq);
        let eos = eos.write_from_fn(|_| 0u8);
        eos.send().map_err(|e| anyhow!("send end-of-stream: {e:?}"))?;
        self.ready.notify().map_err(|e| anyhow!("frames/ready notify: {e:?}"))?;
        self.credits.sent(0);
        let deadline = now_ns() + 60_000_000_000;
        while self.credits.in_flight() > 0 && now_ns() < deadline {
            if self.wait(Duration::from_millis(200))? {
                break;
            }
        }
        // the extractor exits once it has the mapper's ack of the end of stream and this
        if let Err(e) = self.ready.notify_with_custom_event_id(EventId::new(READY_FINISHED)) {
            warn!("frames/ready notify (finished): {e:?}");
        }
        for s in self.hist.summaries() {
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
}
