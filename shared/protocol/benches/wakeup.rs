//! The frame hop with an event wake-up, alone: one process publishes 640x480 RGB frames
//! (921,600 bytes written in place into a loaned sample, the frame service's default settings,
//! which `configs/default.toml` states) at a fixed rate and notifies `frames/ready`; a second process (this
//! binary again) sleeps on the event and stamps each frame as it receives it. What the pipeline's
//! "transport with wake-up" measures, without decoding, CNN, mapper or other processes.
//!
//! `cargo bench -p dejavu-protocol --bench wakeup [-- FRAMES [FPS]]` (default 400 frames at 40/s)
//!
//! Two ways of sleeping, one pass each: `listener` (the listener's blocking wait, the minimal
//! path) and `waitset` (a WaitSet with the listener attached, as the extractor waits). Method
//! and reading: `shared/protocol/benches/README.md`.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use dejavu_protocol::{Endpoint, FrameHeader, PixelFormat, Ports, TransportConfig, now_ns};
use iceoryx2::prelude::*;

const ROLE: &str = "DEJAVU_WAKEUP_ROLE";
const PREFIX: &str = "DEJAVU_WAKEUP_PREFIX";
const W: u32 = 640;
const H: u32 = 480;

fn config(prefix: &str) -> Result<Endpoint> {
    let ice = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/iceoryx2.toml");
    Ok(Endpoint {
        prefix: prefix.to_owned(),
        iceoryx2_config: ice,
        transport: TransportConfig::default(),
    })
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let frames: u64 = args.first().map(|s| s.parse()).transpose().context("FRAMES")?.unwrap_or(400);
    let fps: f64 = args.get(1).map(|s| s.parse()).transpose().context("FPS")?.unwrap_or(40.0);
    if let Ok(role) = std::env::var(ROLE) {
        let prefix = std::env::var(PREFIX).context("prefix")?;
        return receive(&config(&prefix)?, &role, frames);
    }
    println!(
        "frame hop with event wake-up: {frames} frames of {W}x{H} RGB at {fps} frames/s, {} cores",
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    for mode in ["listener", "waitset"] {
        let prefix = format!("dejavu-wakeup-{}-{mode}", std::process::id());
        send(&config(&prefix)?, &prefix, mode, frames, fps)?;
    }
    Ok(())
}

/// The publishing side: starts the receiver, waits until it is subscribed, sends the frames.
fn send(cfg: &Endpoint, prefix: &str, mode: &str, frames: u64, fps: f64) -> Result<()> {
    let ports = Ports::new(cfg, "wakeup-pub").map_err(|e| anyhow!("{e}"))?;
    let publisher = ports.frame_publisher().map_err(|e| anyhow!("{e}"))?;
    let ready = ports.notifier(&ports.names.frames_ready()).map_err(|e| anyhow!("{e}"))?;
    let subscribed = ports.listener(&ports.names.frames_done()).map_err(|e| anyhow!("{e}"))?;
    let exe = std::env::current_exe()?;
    let mut child = Command::new(exe)
        .args([frames.to_string()])
        .env(ROLE, mode)
        .env(PREFIX, prefix)
        .stdout(Stdio::inherit())
        .spawn()
        .context("start the receiving process")?;
    // The receiver says it is subscribed on `frames/done`.
    subscribed
        .timed_wait(|_| {}, Duration::from_secs(10))
        .map_err(|e| anyhow!("wait for the receiver: {e:?}"))?;
    std::thread::sleep(Duration::from_millis(100));
    let period = Duration::from_secs_f64(1.0 / fps);
    let len = (W * H * 3) as usize;
    for seq in 0..frames {
        let sample = publisher.loan_slice_uninit(len).map_err(|e| anyhow!("loan: {e:?}"))?;
        let mut h = FrameHeader::new(seq);
        (h.width, h.height, h.pixel_format) = (W, H, PixelFormat::Rgb8.code());
        // Written in place, as ingest decodes into the sample.
        let mut sample = sample.write_from_fn(|i| (i as u64 ^ seq) as u8);
        h.sent_ns = now_ns();
        *sample.user_header_mut() = h;
        sample.send().map_err(|e| anyhow!("send: {e:?}"))?;
        ready.notify().map_err(|e| anyhow!("notify: {e:?}"))?;
        std::thread::sleep(period);
    }
    let status = child.wait()?;
    if !status.success() {
        return Err(anyhow!("receiver ({mode}) failed: {status}"));
    }
    Ok(())
}

/// The receiving side: sleeps on `frames/ready`, receives, records `receive − sent`.
fn receive(cfg: &Endpoint, mode: &str, frames: u64) -> Result<()> {
    let ports = Ports::new(cfg, "wakeup-sub").map_err(|e| anyhow!("{e}"))?;
    let sub = ports.frame_subscriber().map_err(|e| anyhow!("{e}"))?;
    let listener = ports.listener(&ports.names.frames_ready()).map_err(|e| anyhow!("{e}"))?;
    ports
        .notifier(&ports.names.frames_done())
        .map_err(|e| anyhow!("{e}"))?
        .notify()
        .map_err(|e| anyhow!("notify: {e:?}"))?;
    let mut hist = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)?;
    let drain = |hist: &mut hdrhistogram::Histogram<u64>| -> Result<()> {
        while let Some(s) = sub.receive().map_err(|e| anyhow!("receive: {e:?}"))? {
            let t = now_ns();
            hist.record(t.saturating_sub(s.user_header().sent_ns).max(1))?;
        }
        Ok(())
    };
    let timeout = Duration::from_secs(5);
    if mode == "waitset" {
        let ws = ports.waitset().map_err(|e| anyhow!("{e}"))?;
        let _guard = ws.attach_notification(&listener).map_err(|e| anyhow!("attach: {e:?}"))?;
        let mut last = std::time::Instant::now();
        // Until every frame came, or none for `timeout` (a frame the queue dropped never comes).
        while hist.len() < frames && last.elapsed() < timeout {
            ws.wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
                .map_err(|e| anyhow!("waitset: {e:?}"))?;
            let _ = listener.try_wait(|_| {});
            let before = hist.len();
            drain(&mut hist)?;
            if hist.len() > before {
                last = std::time::Instant::now();
            }
        }
    } else {
        let mut last = std::time::Instant::now();
        while hist.len() < frames && last.elapsed() < timeout {
            listener.timed_wait(|_| {}, timeout).map_err(|e| anyhow!("wait: {e:?}"))?;
            let before = hist.len();
            drain(&mut hist)?;
            if hist.len() > before {
                last = std::time::Instant::now();
            }
        }
    }
    let us = |q: f64| hist.value_at_quantile(q) as f64 / 1e3;
    println!(
        "{mode:>8}: {} frames  p50 {:.1} µs  p90 {:.1} µs  p99 {:.1} µs  max {:.1} µs",
        hist.len(),
        us(0.5),
        us(0.9),
        us(0.99),
        hist.max() as f64 / 1e3
    );
    Ok(())
}
