//! `[source] gstreamer = "PIPELINE"` (cargo feature `gstreamer`): a pipeline description to
//! which dejavu appends `appsink` taking RGB or GRAY8 frames (end the description with
//! `videoconvert`). Each frame is copied once, row by row out of the GStreamer buffer, straight
//! into the loaned shared-memory sample; its stamp is the buffer's PTS as running time plus the
//! pipeline's base time on the monotonic system clock the pipeline is given, so it compares
//! with every other stamp (CLOCK_MONOTONIC ns).
//!
//! The appsink's callback puts each sample into a one-frame slot. A live pipeline (one that
//! does not preroll: a camera, a network stream) with `live_policy = "latest"` replaces an
//! unconsumed frame in the slot by the newer one and counts the replaced one as dropped; with
//! `"block"`, and always for a non-live pipeline (a file), the callback waits until the slot is
//! free, which holds the pipeline back. Ingest takes a frame from the slot when the extractor
//! has a credit free, so no queue grows without bound. End of stream ends the source; an
//! error message on the bus stops it with the element's name and text; a caps change mid-stream
//! (another size or format) is logged and the next frames carry the new size.
//!
//! A frame's seq counts frames from the start of the stream; a restarted ingest
//! (`--resume-after`) skips the frames up to that seq of a non-live pipeline (a file plays from
//! its start again) and numbers a live one's frames on from there.

use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use dejavu_config::{Config, LivePolicy};
use dejavu_protocol::{PixelFormat, now_ns};
use dejavu_telemetry::error_chain;
use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;
use gstreamer_video as gst_video;
use gstreamer_video::prelude::*;
use tracing::{info, warn};

use crate::link::{Frame, Link};

/// The slot between the appsink's streaming thread and ingest.
#[derive(Default)]
struct SlotState {
    sample: Option<gst::Sample>,
    /// Frames replaced before ingest took them (`latest`).
    dropped: u64,
    eos: bool,
    /// Ingest stopped: the callback must not wait any more.
    closed: bool,
}

#[derive(Default)]
struct Slot {
    state: Mutex<SlotState>,
    cond: Condvar,
}

impl Slot {
    fn lock(&self) -> std::sync::MutexGuard<'_, SlotState> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// From the streaming thread: `latest` replaces, otherwise waits for a free slot.
    fn put(&self, sample: gst::Sample, replace: bool) -> Result<gst::FlowSuccess, gst::FlowError> {
        let mut s = self.lock();
        if replace {
            if s.sample.is_some() {
                s.dropped += 1;
            }
        } else {
            while s.sample.is_some() && !s.closed {
                s = self.cond.wait(s).unwrap_or_else(PoisonError::into_inner);
            }
        }
        if s.closed {
            return Err(gst::FlowError::Flushing);
        }
        s.sample = Some(sample);
        self.cond.notify_all();
        Ok(gst::FlowSuccess::Ok)
    }

    fn end(&self) {
        self.lock().eos = true;
        self.cond.notify_all();
    }

    fn close(&self) {
        self.lock().closed = true;
        self.cond.notify_all();
    }

    /// Waits at most `timeout` for a sample; `Ok(None)` on timeout, `Err(())` at end of stream.
    fn take(&self, timeout: Duration) -> Result<Option<gst::Sample>, ()> {
        let s = self.lock();
        let (mut s, _) = self
            .cond
            .wait_timeout_while(s, timeout, |s| s.sample.is_none() && !s.eos)
            .unwrap_or_else(PoisonError::into_inner);
        match s.sample.take() {
            Some(x) => {
                self.cond.notify_all();
                Ok(Some(x))
            }
            None if s.eos => Err(()),
            None => Ok(None),
        }
    }

    fn dropped(&self) -> u64 {
        self.lock().dropped
    }
}

/// An opened (paused) pipeline with dejavu's appsink.
pub struct GstSource {
    pipeline: gst::Pipeline,
    slot: Arc<Slot>,
    live: bool,
    policy: LivePolicy,
    description: String,
}

/// The appsink dejavu appends.
const SINK: &str = "dejavu_appsink";

impl GstSource {
    /// Parses the description, appends the appsink and prerolls (errors name the pipeline).
    pub fn open(description: &str, cfg: &Config) -> Result<Self> {
        gst::init().context("source.gstreamer: GStreamer does not initialise")?;
        let full = format!("{description} ! appsink name={SINK}");
        let ctx = || format!("source.gstreamer \"{description}\"");
        let element = gst::parse::launch(&full).with_context(ctx)?;
        let pipeline = element
            .downcast::<gst::Pipeline>()
            .map_err(|_| anyhow!("{}: does not make a pipeline", ctx()))?;
        let sink = pipeline
            .by_name(SINK)
            .and_then(|e| e.downcast::<gst_app::AppSink>().ok())
            .ok_or_else(|| anyhow!("{}: the appsink was not created", ctx()))?;
        let caps = gst::Caps::builder("video/x-raw")
            .field("format", gst::List::new(["RGB", "GRAY8"]))
            .build();
        sink.set_caps(Some(&caps));
        sink.set_property("sync", false);
        sink.set_max_buffers(1);
        sink.set_drop(false);
        sink.set_property("enable-last-sample", false);
        // the running time of every buffer on CLOCK_MONOTONIC, the clock of all dejavu stamps
        let clock = gst::SystemClock::obtain();
        clock.set_property("clock-type", gst::ClockType::Monotonic);
        pipeline.use_clock(Some(&clock));
        let slot = Arc::new(Slot::default());
        let policy = cfg.source.live_policy.unwrap_or_default();
        let state = pipeline.set_state(gst::State::Paused).map_err(|_| {
            anyhow!("{}: cannot start: {}", ctx(), bus_error(&pipeline).unwrap_or_default())
        })?;
        let live = state == gst::StateChangeSuccess::NoPreroll;
        let replace = live && policy == LivePolicy::Latest;
        let (s1, s2) = (slot.clone(), slot.clone());
        sink.set_callbacks(
            gst_app::AppSinkCallbacks::builder()
                .new_sample(move |sink| {
                    let sample = sink.pull_sample().map_err(|_| gst::FlowError::Eos)?;
                    s1.put(sample, replace)
                })
                .eos(move |_| s2.end())
                .build(),
        );
        Ok(Self { pipeline, slot, live, policy, description: description.to_owned() })
    }

    /// Plays the pipeline and publishes its frames from seq `first`; returns the next seq and
    /// whether a termination request stopped it before the pipeline's end.
    pub fn run(self, cfg: &Config, link: &mut Link<'_>, first: u64) -> Result<(u64, bool)> {
        let r = self.stream(cfg, link, first);
        self.slot.close();
        let _ = self.pipeline.set_state(gst::State::Null);
        r
    }

    fn stream(&self, cfg: &Config, link: &mut Link<'_>, first: u64) -> Result<(u64, bool)> {
        let policy = if !self.live {
            "back-pressure (not live)"
        } else if self.policy == LivePolicy::Latest {
            "latest"
        } else {
            "block"
        };
        info!(pipeline = %self.description, live = self.live, policy, first_seq = first, "gstreamer source");
        self.pipeline.set_state(gst::State::Playing).map_err(|_| {
            anyhow!(
                "source.gstreamer: cannot play: {}",
                bus_error(&self.pipeline).unwrap_or_default()
            )
        })?;
        let bus = self.pipeline.bus().ok_or_else(|| anyhow!("pipeline without a bus"))?;
        let mut seq = first;
        let mut position = 0u64; // frames seen, for skipping a replayed file's first ones
        let mut info: Option<gst_video::VideoInfo> = None;
        let (mut errors, mut skipped) = (0u64, 0u64);
        let mut stopped = false;
        'stream: loop {
            if cfg.source.max_frames > 0 && seq >= cfg.source.max_frames {
                break;
            }
            if link.wait_credit(crate::link::Link::window(cfg))? {
                stopped = true;
                break;
            }
            let sample = loop {
                while let Some(msg) = bus.pop() {
                    check_bus(&msg)?;
                }
                match self.slot.take(Duration::from_millis(100)) {
                    Ok(Some(s)) => break s,
                    Ok(None) => {
                        if link.wait(Duration::ZERO)? {
                            stopped = true;
                            break 'stream;
                        }
                    }
                    Err(()) => {
                        info!("end of stream");
                        break 'stream;
                    }
                }
            };
            position += 1;
            if !self.live && position <= first {
                skipped += 1;
                continue;
            }
            let read_ns = now_ns();
            let frame = match self.frame(&sample, &mut info) {
                Ok(f) => f,
                Err(e) => {
                    errors += 1;
                    warn!("skipping seq {seq}: {}", error_chain(e.as_ref()));
                    seq += 1;
                    continue;
                }
            };
            if let Err(e) = link.publish(seq, read_ns, frame) {
                errors += 1;
                warn!("skipping seq {seq}: {}", error_chain(e.as_ref()));
            }
            seq += 1;
        }
        // an error that ended the stream is the run's error
        while let Some(msg) = bus.pop() {
            check_bus(&msg)?;
        }
        let dropped = self.slot.dropped();
        info!(
            frames = link.published,
            dropped,
            errors,
            skipped_for_resume = skipped,
            next_seq = seq,
            stopped,
            "gstreamer done"
        );
        if dropped > 0 {
            info!(
                "live_policy = \"latest\": {dropped} frames replaced by newer ones before the extractor took them"
            );
        }
        Ok((seq, stopped))
    }

    /// The sample as a frame: its size and format from its caps, stamp from its PTS.
    fn frame<'s>(
        &self,
        sample: &'s gst::Sample,
        info: &mut Option<gst_video::VideoInfo>,
    ) -> Result<Frame<'s>> {
        let caps = sample.caps().ok_or_else(|| anyhow!("sample without caps"))?;
        let vi = gst_video::VideoInfo::from_caps(caps).context("caps")?;
        if info.as_ref() != Some(&vi) {
            if let Some(old) = info.as_ref() {
                info!(
                    "caps changed mid-stream: {}x{} {} -> {}x{} {}",
                    old.width(),
                    old.height(),
                    old.format().to_str(),
                    vi.width(),
                    vi.height(),
                    vi.format().to_str()
                );
            }
            *info = Some(vi.clone());
        }
        let format = match vi.format() {
            gst_video::VideoFormat::Rgb => PixelFormat::Rgb8,
            gst_video::VideoFormat::Gray8 => PixelFormat::Gray8,
            f => bail!("format {} (the appsink takes RGB and GRAY8)", f.to_str()),
        };
        let buffer = sample.buffer().ok_or_else(|| anyhow!("sample without a buffer"))?;
        let stamp_ns = self.stamp(sample, buffer).unwrap_or_else(now_ns);
        let (width, height) = (vi.width(), vi.height());
        Ok(Frame {
            width,
            height,
            format,
            stamp_ns,
            source_index: 0,
            write: Box::new(move |dst: &mut [u8]| {
                let frame = gst_video::VideoFrameRef::from_buffer_ref_readable(buffer, &vi)
                    .map_err(|_| anyhow!("cannot map the buffer"))?;
                let stride = usize::try_from(frame.plane_stride()[0]).context("stride")?;
                let data = frame.plane_data(0).context("plane")?;
                let row = width as usize * format.channels();
                for (y, out) in dst.chunks_exact_mut(row).enumerate() {
                    let src = data
                        .get(y * stride..y * stride + row)
                        .ok_or_else(|| anyhow!("buffer shorter than {height} rows"))?;
                    out.copy_from_slice(src);
                }
                Ok(())
            }),
        })
    }

    /// Base time + running time of the buffer's PTS (CLOCK_MONOTONIC ns).
    fn stamp(&self, sample: &gst::Sample, buffer: &gst::BufferRef) -> Option<u64> {
        let pts = buffer.pts()?;
        let segment = sample.segment()?.downcast_ref::<gst::ClockTime>()?;
        let running = segment.to_running_time(pts)?;
        let base = self.pipeline.base_time()?;
        Some((base + running).nseconds())
    }
}

/// The first error message waiting on the pipeline's bus, as text.
fn bus_error(pipeline: &gst::Pipeline) -> Option<String> {
    let bus = pipeline.bus()?;
    while let Some(msg) = bus.pop() {
        if let Err(e) = check_bus(&msg) {
            return Some(error_chain(e.as_ref()));
        }
    }
    None
}

/// An error message is an error; warnings are logged.
fn check_bus(msg: &gst::Message) -> Result<()> {
    let from = || msg.src().map(|s| s.path_string().to_string()).unwrap_or_default();
    match msg.view() {
        gst::MessageView::Error(e) => bail!(
            "source.gstreamer: error from {}: {} ({})",
            from(),
            e.error(),
            e.debug().map(|d| d.to_string()).unwrap_or_default()
        ),
        gst::MessageView::Warning(w) => {
            warn!("gstreamer warning from {}: {}", from(), w.error());
            Ok(())
        }
        _ => Ok(()),
    }
}
