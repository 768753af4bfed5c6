//! # dejavu-mapper
//!
//! Map/index process: subscribes to descriptors, appends them to the durable map (dejavu-index
//! `DurableMap`, the file format is in docs/MAPFILE.md), decides for each stored frame whether it
//! closes a loop ([`loops`]: by default the online sequence matcher over the frame's exact
//! distances to the places older than the exclusion window, self-calibrated; or, with
//! `mapper.matcher = "single"`, the nearest such place under `mapper.threshold`, the rule of
//! `dejavu eval`; up to `mapper.search_batch` stored frames are tested in one pass over the map),
//! publishes each decision as a `LoopClosure` (accepted on `{prefix}/closures`, rejected with its
//! status on `{prefix}/candidates`; the sequence matcher's once `mapper.sequence.lookahead` more
//! frames have come, the frame's header kept meanwhile, and every decision still waiting at the
//! end of the stream and at the mapper's stop) and `MapAck`s, and answers request-response queries (best k
//! for a stored seq, best k for a sent descriptor, statistics with per-stage latency summaries).
//!
//! Each descriptor is acked as soon as it is stored: between two passes of the loop test the
//! mapper stores and acks what arrived meanwhile and answers queries, so a backlog of loop
//! tests delays neither. The backlog is bounded: with `mapper.max_backlog` frames awaiting
//! their test, it takes no more descriptors until it has caught up (back-pressure then reaches
//! the extractor through its ack window).
//!
//! With the sequence matcher each accepted closure's place link is written to the map file (a
//! link entry, docs/MAPFILE.md) before the closure is published. A restarted mapper reloads the
//! map file and, with the sequence matcher, links every stored link's places and replays the
//! map's last `mapper.replay_frames` frames through the matcher before it serves, rebuilding its
//! state (its links whatever the map's length; its path scores exactly when the whole map is
//! replayed), and writes the links of replayed frames stored but never decided. Descriptors
//! replayed from the service history whose seq is already stored are acknowledged as duplicates
//! and not appended again, but their decision is published again (the sequence matcher's
//! remembered one: a frame feeds the matcher once; the single-frame rule tests it again): a crash
//! may have come between a frame's storing and its loop test, so decisions are published at least
//! once (a client that must not see one twice keys them by query seq).
//! The map is searched as `mapper.index` says (exact, or an HNSW graph re-ranked exactly,
//! automatically past dejavu-index `AUTO_MIN_PLACES`); the graph is reloaded from
//! `<map_file>.index` when that file matches the map file, else rebuilt from the map file with a
//! warning naming it (docs/MAPFILE.md, The index file). A new map file stores `mapper.codes`
//! (f32 or f16) and records `mapper.projection`; an existing one of another projection, or of
//! format version 1, is refused naming the file.
//! A map file that cannot be read (bad magic, header, or a corrupt record followed by valid
//! ones) stops the mapper with an error naming the file; the file is left as it is. Bad
//! descriptors (wrong dim, NaN, other protocol version) and bad queries are logged / answered
//! with an error status; the mapper keeps running. A write the map file refuses (a full disk)
//! is undone, held and tried again every second ([`held`]), the mapper answering queries
//! meanwhile and taking no descriptors.

mod decide;
mod held;
mod loops;
mod queries;
mod startup;
mod store;

use startup::{
    catch_file_size_signal, check_start, enter_session, open_existing, start_keyframes, start_rule,
};

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Result, anyhow};
use clap::Parser;
use dejavu_config::Config;
use dejavu_index::{DurableMap, Link, Session};
use dejavu_protocol::ports::{AckPublisher, ClosurePublisher, IpcNotifier};
use dejavu_protocol::{ACK_RESET, DescriptorHeader, EXIT_PERMANENT, Ports, update_event};
use dejavu_sequence::Keyframes;
use dejavu_telemetry::StageHistograms;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use tracing::info;

#[derive(Parser)]
#[command(
    name = "dejavu-mapper",
    version,
    about = "Store descriptors, detect loop closures, answer queries"
)]
struct Args {
    /// Pipeline configuration (TOML).
    #[arg(long)]
    config: PathBuf,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    if let Err(e) = dejavu_telemetry::init_tracing("mapper") {
        eprintln!("[mapper] warning: {e}");
    }
    match run(&args.config) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{}", dejavu_telemetry::error_chain(e.as_ref()));
            if e.downcast_ref::<Permanent>().is_some() {
                std::process::ExitCode::from(EXIT_PERMANENT)
            } else {
                std::process::ExitCode::FAILURE
            }
        }
    }
}

/// An error no restart can fix (a bad key, an unwritable map folder, a map of another
/// traversal): the process exits with [`EXIT_PERMANENT`] and the supervisor does not retry.
#[derive(Debug)]
struct Permanent(String);

impl std::fmt::Display for Permanent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Permanent {}

fn permanent(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::Error::new(Permanent(e.to_string()))
}

struct Mapper {
    cfg: Config,
    map: Option<DurableMap>,
    hist: StageHistograms,
    closures_pub: ClosurePublisher,
    candidates_pub: ClosurePublisher,
    acks_pub: AckPublisher,
    updates: IpcNotifier,
    closures: u64,
    /// Rejected candidates published.
    candidates: u64,
    rejected: u64,
    received: u64,
    duplicates: u64,
    gaps: u64,
    skipped: u64,
    /// The generation of the last gap logged (one warning per rewind, not per descriptor).
    gap_logged: Option<u32>,
    model: String,
    /// Frames stored (and acked) whose loop test has not run yet, oldest first.
    pending: Vec<Pending>,
    /// The file-and-map insert times (ns) of the frames stored in the batch
    /// [`Mapper::store_arrived`] receives, recorded with their share of the graph's batch insert.
    inserted_ns: Vec<u64>,
    /// The headers of frames loop-tested whose decision waits for the sequence matcher's
    /// look-ahead (`mapper.sequence.lookahead`), oldest first, each with when its loop test
    /// ran (ns).
    awaiting: Vec<(DescriptorHeader, u64)>,
    /// The loop-closure rule and its state.
    rule: loops::Rule,
    /// The session this run's frames are stored in: frame `n` of the source is stored as seq
    /// `session.seq_base + n` (acks speak the source's numbering). `None` until the map exists.
    session: Option<Session>,
    /// Which frames become places (`mapper.keyframes`), its state rebuilt from the session's
    /// last places.
    keyframes: Keyframes,
    /// Frames loop-tested and not stored (not keyframes) by this process.
    not_stored: u64,
    /// The last frame (source numbering) decided not to be stored after the map's end: acks'
    /// `last_seq` count it. A restarted mapper forgets it, and ingest sends such frames again.
    decided: Option<u64>,
    /// The frame whose record the map file refused ([`held`]), written again every
    /// [`held::RETRY`]; no descriptor is taken meanwhile.
    held_place: Option<held::Place<'static>>,
    /// Links the map file refused, written again before the decisions that made them are
    /// published.
    held_links: Vec<Link>,
    /// Decisions waiting for their links to be written, oldest first.
    held_decisions: Vec<held::Decisions>,
    /// The end of the stream, held while decisions wait for their links.
    held_end: Option<DescriptorHeader>,
    /// The session this run is to store its frames in, whose entry the map file refused at the
    /// start: entered once the write succeeds.
    held_session: bool,
    /// Since when writes to the map file are refused (`None`: they are not).
    blocked: Option<held::Blocked>,
}

/// A frame stored in the map whose loop test has not run yet.
struct Pending {
    h: DescriptorHeader,
    recv: u64,
    /// Its seq in the map (the session's first seq plus the frame's).
    seq: u64,
    /// The descriptor of a frame that is not stored (not a keyframe); `None` for a stored one.
    unstored: Option<Vec<f32>>,
}

fn run(config: &Path) -> Result<()> {
    let cfg = Config::load(config).map_err(permanent)?;
    check_start(&cfg)?;
    catch_file_size_signal()?;
    // Before the search pool starts, so that its threads inherit it.
    let layout = cfg.cpu.resolved(&dejavu_sched::current_affinity()?);
    dejavu_sched::pin_process("cpu.mapper", &layout.mapper)?;
    if cfg.mapper.threads > 0 {
        // the map search (dejavu-index) spreads over rayon's global pool
        rayon::ThreadPoolBuilder::new().num_threads(cfg.mapper.threads).build_global().map_err(
            |e| {
                anyhow!(
                    "mapper.threads = {}: cannot build the search thread pool: {e}",
                    cfg.mapper.threads
                )
            },
        )?;
    }
    let map = open_existing(&cfg)?;
    if let Some(m) = &map
        && m.map().spec().layer != cfg.mapper.layer
    {
        return Err(permanent(format!(
            "map file {} holds layer '{}' but mapper.layer is '{}': use another map_file",
            cfg.mapper.map_file.display(),
            m.map().spec().layer,
            cfg.mapper.layer
        )));
    }
    let mut map = map;
    // a new session's entry, or the replay's links, that the map file refuses (a full disk) are
    // held as the frames' writes are ([`held`])
    let mut refused_session = None;
    let session = match map.as_mut().map(|dm| enter_session(dm, &cfg)) {
        Some(Ok(s)) => Some(s),
        Some(Err(e)) if held::not_written(&e).is_some() => {
            refused_session = Some(e);
            None
        }
        Some(Err(e)) => return Err(e),
        None => None,
    };
    let (rule, unwritten) = start_rule(&cfg, map.as_mut())?;
    let keyframes = start_keyframes(&cfg, map.as_ref(), session.as_ref());
    let ports = Ports::new(&cfg.endpoint(), "dejavu-mapper")?;
    let sub = ports.descriptor_subscriber()?;
    let desc_ready = ports.listener(&ports.names.descriptors_ready())?;
    let server = ports.query_server(cfg.mapper.k_max as usize)?;
    let query_ready = ports.listener(&ports.names.query_ready())?;
    let mut m = Mapper {
        model: map.as_ref().map(|m| m.map().spec().model.clone()).unwrap_or_default(),
        map,
        hist: StageHistograms::new(),
        closures_pub: ports.closure_publisher()?,
        candidates_pub: ports.candidate_publisher()?,
        acks_pub: ports.ack_publisher()?,
        updates: ports.notifier(&ports.names.map_updates())?,
        closures: 0,
        candidates: 0,
        rejected: 0,
        received: 0,
        duplicates: 0,
        gaps: 0,
        skipped: 0,
        gap_logged: None,
        pending: Vec::new(),
        inserted_ns: Vec::new(),
        awaiting: Vec::new(),
        rule,
        session,
        keyframes,
        not_stored: 0,
        decided: None,
        held_place: None,
        held_links: Vec::new(),
        held_decisions: Vec::new(),
        held_end: None,
        held_session: refused_session.is_some(),
        blocked: None,
        cfg: cfg.clone(),
    };
    if let Some(m_err) = refused_session.as_ref().and_then(held::not_written) {
        let what = "the session entry could not be written: the session starts once it is";
        m.refused(what, m_err);
    }
    if let Some((links, e)) = unwritten {
        let what = format!("{} links of the replayed frames could not be written", links.len());
        m.refused(&what, &e);
        m.held_links = links;
    }
    let ws = ports.waitset()?;
    let _g1 = ws.attach_notification(&desc_ready).map_err(|e| anyhow!("waitset attach: {e:?}"))?;
    let _g2 = ws.attach_notification(&query_ready).map_err(|e| anyhow!("waitset attach: {e:?}"))?;
    info!(
        records = m.map.as_ref().map_or(0, |d| d.map().len()),
        map_file = %cfg.mapper.map_file.display(),
        layer = %cfg.mapper.layer,
        matcher = ?cfg.mapper.matcher,
        keyframes = ?cfg.mapper.keyframe_rule(),
        threshold = ?cfg.mapper.threshold,
        exclude_window = cfg.mapper.exclude_window,
        session = m.session.as_ref().map_or(cfg.mapper.session.as_deref().unwrap_or("(at the first frame)"), |s| s.name.as_str()),
        flush = %cfg.mapper.flush,
        index = %cfg.mapper.index,
        approximate = m.map.as_ref().is_some_and(|d| d.map().is_approximate()),
        "mapper started"
    );
    // A (re)started mapper: the extractor forgets the acks it waited for, ingest sends again
    // everything after the map's end (what the previous mapper had received but not stored).
    m.send_ack(m.last_seq().map_or(0, |s| s), ACK_RESET, 0)?;
    m.notify(update_event::ACK);
    loop {
        // History replayed at connect arrives without an event: always drain before waiting.
        // Store (and ack) everything that has arrived, then test the stored frames for loops,
        // at most `mapper.search_batch` per pass over the map; between passes store and ack what
        // came meanwhile and answer queries, so neither acks nor queries wait for a backlog.
        m.store_arrived(&sub)?;
        while !m.pending.is_empty() {
            let n = m.pending.len().min(cfg.mapper.search_batch);
            let batch: Vec<Pending> = m.pending.drain(..n).collect();
            m.test_loops(batch)?;
            m.store_arrived(&sub)?;
            m.serve_queries(&server)?;
        }
        m.serve_queries(&server)?;
        // a held write is tried again every held::RETRY, events or not
        let wait = if m.blocked.is_some() { held::RETRY / 4 } else { Duration::from_secs(1) };
        let r = ws
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, wait)
            .map_err(|e| anyhow!("waitset: {e:?}"))?;
        let _ = desc_ready.try_wait(|_| {});
        let _ = query_ready.try_wait(|_| {});
        // SIGINT and SIGTERM come as a termination request; an interrupted wait (any other
        // signal, a stopped and continued process) is no reason to stop
        if r == WaitSetRunResult::TerminationRequest {
            break;
        }
    }
    m.decide_waiting()?;
    m.stop_held();
    m.sync_map("final map sync")?;
    info!(
        records = m.map.as_ref().map_or(0, |d| d.map().len()),
        closures = m.closures,
        candidates = m.candidates,
        rejected = m.rejected,
        duplicates = m.duplicates,
        gaps = m.gaps,
        skipped = m.skipped,
        not_stored = m.not_stored,
        "mapper stopped"
    );
    Ok(())
}
