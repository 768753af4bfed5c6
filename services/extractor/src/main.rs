//! # dejavu-extractor
//!
//! Feature-extractor process: subscribes to frames, preprocesses each one straight from the
//! shared-memory pixel slice (dejavu-image `Preprocessor::run_raw`; gray8 frames are expanded to
//! RGB first), runs the CNN (backend from `model.backend`: cpu, gpu or auto, through
//! dejavu-engine-wgpu `open_backend`), and publishes one L2-normalised descriptor message per
//! configured layer, each carrying the frame's stage stamps plus preprocess / forward times.
//!
//! Each descriptor also carries when the extractor became idle for the frame (done with the
//! previous one), so that the mapper can split publish -> receive into queue wait and transport.
//!
//! It takes a frame only while fewer than `transport.descriptor_in_flight` of its frames
//! wait for the mapper's ack (`acks` service, woken by `map/updates`), so a mapper slower than
//! the CNN slows the whole pipeline down instead of overflowing the descriptor queue.
//!
//! After each frame it hands a credit back to ingest on `frames/done` (back-pressure), tagged
//! with the frame's generation (`dejavu_protocol::frame_events`). Frames with an unknown pixel
//! format, an impossible size or another protocol version are logged and skipped; the extractor
//! keeps running. End of stream is forwarded to the mapper; the extractor exits 0 once ingest
//! says it is finished and the mapper has acknowledged the last end of stream forwarded (an
//! acknowledged end of stream alone is not enough: ingest may have rewound past it, after a
//! restarted mapper, and will send its frames and a new end again), telling ingest it leaves
//! (`DONE_LEAVING`). Ingest stays until then and answers a (re)started extractor's reset with
//! its "finished" again, so an extractor restarted after ingest's last frame leaves too.
//! Stopped by SIGINT/SIGTERM before that, it exits `EXIT_STOPPED`, so the supervisor restarts it.
//!
//! What can never work is refused before any frame, naming the key, with exit status
//! `EXIT_PERMANENT` (the supervisor does not retry): a layer the model lacks, more threads than
//! CPUs, a layer larger than `transport.max_descriptor_dim`, a model that cannot be loaded, a
//! `model.projection` file that is unreadable, damaged or made for another model or layer.
//!
//! With `model.projection` (dejavu-projection, docs/algorithms/projection.md) the layer the
//! projection names is published as its D projected, L2-normalised values instead of the full
//! layer; the projection runs on this thread right after the forward pass and counts in its time.

mod duty;
mod publish;
mod startup;

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use clap::Parser;
use dejavu_config::Config;
use dejavu_engine::Extractor;
use dejavu_protocol::frame_events::{
    DONE_LEAVING, DONE_RESET, READY_FINISHED, credit as credit_id,
};
use dejavu_protocol::{
    DescriptorHeader, FLAG_END_OF_STREAM, FrameHeader, Name, PixelFormat, Ports, now_ns,
};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use tracing::{info, info_span, warn};

use crate::duty::Duty;
use crate::publish::{Stamps, publish};
use crate::startup::{
    Permanent, check_layers, load_projection, permanent, place_main_thread, repo_models,
};

/// While the ack window is full, a warning this often (the extractor keeps waiting: going on
/// would overflow the descriptor queue; a restarted mapper's reset ack releases the window).
const ACK_WAIT_WARNING: Duration = Duration::from_secs(10);

#[derive(Parser)]
#[command(name = "dejavu-extractor", version, about = "Turn frames into CNN descriptors")]
struct Args {
    /// Pipeline configuration (TOML).
    #[arg(long)]
    config: PathBuf,
    /// Extra model search directories (before DEJAVU_MODELS and ../shared/models).
    #[arg(long)]
    models_dir: Vec<PathBuf>,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    if let Err(e) = dejavu_telemetry::init_tracing("extractor") {
        eprintln!("[extractor] warning: {e}");
    }
    match run(&args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) if e.downcast_ref::<Stopped>().is_some() => {
            tracing::info!("{e}");
            std::process::ExitCode::from(dejavu_protocol::EXIT_STOPPED)
        }
        Err(e) => {
            tracing::error!("{}", dejavu_telemetry::error_chain(e.as_ref()));
            if e.downcast_ref::<Permanent>().is_some() {
                std::process::ExitCode::from(dejavu_protocol::EXIT_PERMANENT)
            } else {
                std::process::ExitCode::FAILURE
            }
        }
    }
}

fn run(args: &Args) -> Result<()> {
    let cfg = Config::load(&args.config).map_err(permanent)?;
    // One engine thread per CPU the process may use, counted before the layout below narrows
    // this thread's CPUs: the main thread and the workers share the work.
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    if cfg.model.threads > cpus {
        return Err(permanent(format!(
            "model.threads = {}: this machine gives the process {cpus} CPU(s); use at most {cpus} (0 = all)",
            cfg.model.threads
        )));
    }
    let threads = if cfg.model.threads == 0 { cpus } else { cfg.model.threads };
    let start_cpus = dejavu_sched::current_affinity()?;
    let layout = cfg.cpu.resolved(&start_cpus);
    // The engine's workers, started below, inherit this.
    dejavu_sched::pin_process("cpu.extractor_workers", &layout.extractor_workers)?;
    let mut dirs = args.models_dir.clone();
    dirs.extend(repo_models(&args.config));
    let search = dejavu_net::SearchPath::standard(&dirs, "--models-dir / repository models/");
    let model = dejavu_net::load_model(&cfg.model.name, &search)
        .map_err(|e| permanent(format!("model.name '{}': {e}", cfg.model.name)))?;
    let dims = check_layers(&cfg, &model)?;
    let projection = load_projection(&cfg, &model, &dims)?;
    let mut projected = vec![0.0f32; projection.as_ref().map_or(0, |(_, p)| p.out_dim())];
    let backend = dejavu_engine_wgpu::open_backend(cfg.model.backend.into(), &model, threads)
        .with_context(|| format!("model.backend '{}'", cfg.model.backend))?;
    let mut pre =
        dejavu_image::Preprocessor::new(model.preprocess.clone()).context("model preprocessing")?;
    let mut extractor = Extractor::new(model, backend);
    place_main_thread(&layout, cfg.cpu.extractor_slice_us, &start_cpus)?;
    info!(model = %extractor.model.name, backend = %extractor.backend.name(), layers = ?cfg.model.layers, "extractor ready");
    let model_name =
        Name::new(&extractor.model.name).unwrap_or_else(|_| Name::truncated(&extractor.model.name));
    let layer_names: Vec<Name> = cfg
        .model
        .layers
        .iter()
        .map(|l| Name::new(l))
        .collect::<Result<_, _>>()
        .context("model.layers")?;

    let ports = Ports::new(&cfg.endpoint(), "dejavu-extractor")?;
    let sub = ports.frame_subscriber()?;
    let frames_ready = ports.listener(&ports.names.frames_ready())?;
    let done = ports.notifier(&ports.names.frames_done())?;
    let publisher = ports.descriptor_publisher()?;
    let desc_ready = ports.notifier(&ports.names.descriptors_ready())?;
    // back-pressure from the mapper: acks of stored descriptors, woken by map/updates
    let acks = ports.ack_subscriber()?;
    let map_updates = ports.listener(&ports.names.map_updates())?;
    let window = cfg.transport.descriptor_in_flight;
    let mut unacked: VecDeque<u64> = VecDeque::with_capacity(window + 1);
    let mut blocked_since: Option<u64> = None;
    let mut warned_at = 0u64;
    // the last end of stream forwarded and the last one the mapper acknowledged (seq,
    // generation), and whether ingest said it is finished (`frames/ready`): exit when they agree
    let mut eos_forwarded: Option<(u64, u32)> = None;
    let mut eos_acked: Option<(u64, u32)> = None;
    let mut ingest_finished = false;
    // the mapper acknowledged the end and ingest is finished: the work is done
    let mut finished = false;
    let ws = ports.waitset()?;
    let _g = ws.attach_notification(&frames_ready).map_err(|e| anyhow!("waitset attach: {e:?}"))?;
    let _g2 = ws.attach_notification(&map_updates).map_err(|e| anyhow!("waitset attach: {e:?}"))?;
    // a (re)started extractor has an empty queue: ingest may forget outstanding credits
    let _ = done.notify_with_custom_event_id(EventId::new(DONE_RESET));

    let mut input = vec![0.0f32; extractor.input_len()];
    let mut rgb_scratch: Vec<u8> = Vec::new();
    let mut frame_name = String::with_capacity(32);
    let max_bytes = cfg.transport.max_frame_bytes();
    let mut prev_publish_ns = 0u64;
    let mut frames = 0u64;
    let mut bad = 0u64;
    // When this process last became idle (started, or done with a frame): a frame sent before
    // it waited in the queue; transport is measured from the later of the two (see
    // DescriptorHeader::extractor_idle_ns). Not re-stamped after an empty receive or a wake-up.
    let mut idle_since = now_ns();
    let mut duty = Duty::default();
    'run: loop {
        loop {
            // Take the next frame only while fewer than `window` descriptors wait for the
            // mapper's ack: a slower mapper then slows ingest down (through the frame credits)
            // instead of overflowing the descriptor queue, which would drop descriptors.
            // A stored, duplicate or refused (gap) descriptor is answered: it leaves the window.
            // A reset (a restarted mapper) answers them all: what the old one held is lost and
            // ingest sends it again.
            while let Some(a) = acks.receive().map_err(|e| anyhow!("acks receive: {e:?}"))? {
                if a.validate().is_err() {
                    continue;
                }
                if a.is_end_of_stream() {
                    eos_acked = Some((a.seq, a.generation));
                } else if a.flags & dejavu_protocol::ACK_RESET != 0 {
                    if !unacked.is_empty() {
                        info!(
                            waiting = unacked.len(),
                            "the mapper (re)started: not waiting for the previous one's acks"
                        );
                    }
                    unacked.clear();
                } else {
                    while unacked.front().is_some_and(|&s| s <= a.seq) {
                        unacked.pop_front();
                    }
                }
            }
            // ingest is finished when the mapper acknowledged the end of its traversal; an end
            // this process forwarded must be acknowledged too (none: a predecessor forwarded it)
            if ingest_finished && (eos_forwarded.is_none() || eos_acked == eos_forwarded) {
                info!(frames, bad, "the mapper acknowledged end of stream and ingest is finished");
                // ingest stays until it hears this (it tells a restarted extractor again)
                if let Err(e) = done.notify_with_custom_event_id(EventId::new(DONE_LEAVING)) {
                    warn!("frames/done notify (leaving): {e:?}");
                }
                finished = true;
                break 'run;
            }
            if unacked.len() >= window {
                let now = now_ns();
                let since = *blocked_since.get_or_insert(now);
                if now - since.max(warned_at) >= ACK_WAIT_WARNING.as_nanos() as u64 {
                    warned_at = now;
                    warn!(
                        unacked = unacked.len(),
                        "no ack from the mapper for {:.0} s; waiting (frames stay with ingest)",
                        (now - since) as f64 * 1e-9
                    );
                }
                // A publisher hands its history to a new subscriber (a restarted mapper) only
                // when it updates its connections, which sending does: blocked here, it must do
                // so itself, or the new mapper never sees the frames it is to acknowledge.
                if let Err(e) = publisher.update_connections() {
                    warn!("descriptors: connecting to a new mapper: {e:?}");
                }
                break;
            }
            if let Some(since) = blocked_since.take() {
                duty.ack_wait += now_ns().saturating_sub(since);
                // ready again only now: a frame that came during the wait for acks queued
                idle_since = now_ns();
            }
            let Some(sample) = sub.receive().map_err(|e| anyhow!("frames receive: {e:?}"))? else {
                break;
            };
            let recv = now_ns();
            duty.start.get_or_insert(recv);
            let idle = idle_since;
            let h: FrameHeader = *sample.user_header();
            let credit = || {
                if let Err(e) =
                    done.notify_with_custom_event_id(EventId::new(credit_id(h.generation)))
                {
                    warn!("frames/done notify: {e:?}");
                }
            };
            if h.check_version().is_ok() && h.is_end_of_stream() {
                drop(sample);
                let mut eos = publisher.loan_slice_uninit(0).map_err(|e| anyhow!("loan: {e:?}"))?;
                *eos.user_header_mut() = DescriptorHeader {
                    flags: FLAG_END_OF_STREAM,
                    prev_seq: h.prev_seq,
                    generation: h.generation,
                    ..DescriptorHeader::new(h.seq)
                };
                eos.write_from_fn(|_| 0.0)
                    .send()
                    .map_err(|e| anyhow!("send end of stream: {e:?}"))?;
                let _ = desc_ready.notify();
                credit();
                eos_forwarded = Some((h.seq, h.generation));
                info!(frames, bad, "end of stream forwarded; waiting for the mapper's ack");
                continue;
            }
            'frame: {
                let _span = info_span!("frame", seq = h.seq).entered();
                let format = match h.validate(sample.payload().len(), max_bytes) {
                    Ok(f) => f,
                    Err(e) => {
                        bad += 1;
                        warn!("frame refused: {e}");
                        drop(sample);
                        credit();
                        break 'frame;
                    }
                };
                let t0 = now_ns();
                let (w, hh) = (h.width as usize, h.height as usize);
                let rgb: &[u8] = match format {
                    PixelFormat::Rgb8 => sample.payload(),
                    PixelFormat::Gray8 => {
                        rgb_scratch.clear();
                        rgb_scratch.extend(sample.payload().iter().flat_map(|&g| [g, g, g]));
                        &rgb_scratch
                    }
                };
                frame_name.clear();
                let _ = write!(frame_name, "frame {}", h.seq); // reused buffer: no allocation per frame
                let pre_result = pre.run_raw(rgb, w, hh, &frame_name, &mut input);
                drop(sample);
                // the pixels are consumed: give ingest its credit before the (long) forward pass
                credit();
                if let Err(e) = pre_result {
                    bad += 1;
                    warn!("frame {} preprocess: {e}", h.seq);
                    break 'frame;
                }
                let t1 = now_ns();
                let descs = match extractor.describe_inputs(&input, 1, &cfg.model.layers) {
                    Ok(d) => d,
                    Err(e) => {
                        bad += 1;
                        warn!("frame {} forward: {e}", h.seq);
                        break 'frame;
                    }
                };
                if let Some((pi, p)) = &projection {
                    let full = descs.get(*pi).and_then(|d| d.row(0)).unwrap_or(&[]);
                    if let Err(e) = p.apply_into(full, &mut projected) {
                        bad += 1;
                        warn!("frame {} projection: {e}", h.seq);
                        break 'frame;
                    }
                }
                let t2 = now_ns();
                duty.compute += t2 - t0;
                unacked.push_back(h.seq);
                for (i, (d, lname)) in descs.iter().zip(&layer_names).enumerate() {
                    let stamps = Stamps {
                        idle,
                        recv,
                        preprocess_ns: t1 - t0,
                        forward_ns: t2 - t1,
                        prev_publish_ns,
                    };
                    let row = match &projection {
                        Some((pi, _)) if *pi == i => Some(&projected[..]),
                        _ => d.row(0),
                    };
                    prev_publish_ns = publish(
                        &publisher,
                        d,
                        row,
                        &h,
                        i,
                        layer_names.len(),
                        model_name,
                        *lname,
                        &stamps,
                    )?;
                }
                if let Err(e) = desc_ready.notify() {
                    warn!("descriptors/ready notify: {e:?}");
                }
                frames += 1;
                duty.publish += now_ns() - t2;
            }
            idle_since = now_ns();
        }
        let sleep = now_ns();
        let r = ws
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Continue,
                Duration::from_secs(1),
            )
            .map_err(|e| anyhow!("waitset: {e:?}"))?;
        if blocked_since.is_none() && duty.start.is_some() {
            duty.frame_wait += now_ns() - sleep;
        }
        let _ = frames_ready.try_wait(|ev| {
            if ev.id.as_value() == READY_FINISHED {
                ingest_finished = true;
            }
        });
        let _ = map_updates.try_wait(|_| {});
        // SIGINT and SIGTERM come as a termination request; an interrupted wait (any other
        // signal, a stopped and continued process) is no reason to stop
        if r == WaitSetRunResult::TerminationRequest {
            break;
        }
    }
    duty.log(frames);
    info!(frames, bad, "extractor stopped");
    if finished { Ok(()) } else { Err(Stopped.into()) }
}

/// Stopped by a termination request before ingest was finished: the extractor exits
/// `EXIT_STOPPED`, not 0, so that the supervisor restarts it (0 would say its work is done).
#[derive(Debug)]
struct Stopped;

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("stopped by a termination request before ingest was finished")
    }
}

impl std::error::Error for Stopped {}
