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
//! with an error status; the mapper keeps running.

mod loops;

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use clap::Parser;
use dejavu_config::{Config, MatcherKind};
use dejavu_index::{
    DurableMap, FlushPolicy, IndexOptions, MapFile, MapFormat, MapSpec, Session, UNNAMED_SESSION,
};
use dejavu_protocol::ports::{AckPublisher, ClosurePublisher, IpcNotifier};
use dejavu_protocol::{
    ACK_DUPLICATE, ACK_DURABLE, ACK_GAP, ACK_NOT_STORED, ACK_RESET, DescriptorHeader,
    EXIT_PERMANENT, FLAG_END_OF_STREAM, LoopClosure, MapAck, MapStats, Match, NO_SEQ, Name,
    PROTOCOL_VERSION, Ports, QueryKind, ResponseHeader, now_ns, status, update_event,
};
use dejavu_sequence::{KeyframeRule, Keyframes};
use dejavu_telemetry::{Stage, StageHistograms};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use tracing::{debug, info, info_span, warn};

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

/// Refuses, before any descriptor, what can never work: more search threads than CPUs, a map
/// folder that is missing, not a folder or not writable, a map file that cannot be written.
fn check_start(cfg: &Config) -> Result<()> {
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    if cfg.mapper.threads > cpus {
        return Err(permanent(format!(
            "mapper.threads = {}: this machine gives the process {cpus} CPU(s); use at most {cpus} (0 = all)",
            cfg.mapper.threads
        )));
    }
    let file = &cfg.mapper.map_file;
    let dir = file.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let bad = |why: String| {
        permanent(format!(
            "mapper.map_file {}: {why}; set mapper.map_file to a writable place",
            file.display()
        ))
    };
    if !dir.is_dir() {
        return Err(bad(format!("its folder {} does not exist or is not a folder", dir.display())));
    }
    if file.exists() {
        std::fs::OpenOptions::new()
            .append(true)
            .open(file)
            .map_err(|e| bad(format!("cannot be opened for writing: {e}")))?;
    } else {
        let probe = dir.join(format!(".dejavu-write-probe-{}", std::process::id()));
        std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&probe)
            .map_err(|e| bad(format!("its folder {} is not writable: {e}", dir.display())))?;
        let _ = std::fs::remove_file(&probe);
    }
    Ok(())
}

/// Two descriptors of one image computed again (another run, another thread count) differ by
/// rounding; descriptors of two images by far more (L2-normalised: 0.3 to 1.4 on the bundled
/// sequences). A stored seq whose new descriptor is farther than this is another traversal's.
const SAME_FRAME_DISTANCE: f32 = 0.05;

fn distance(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>().sqrt()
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

/// Now, in ns since the Unix epoch.
fn unix_ns_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// The session this run stores its frames in (`mapper.session`, docs/MAPFILE.md, Sessions):
/// the map's newest session when it has that name (a restarted mapper continues it) or when no
/// name is configured; a new session otherwise (named `unnamed` when no name is configured).
/// A name of an older map session is refused: a session's frames are contiguous in the map.
fn enter_session(dm: &mut DurableMap, cfg: &Config) -> Result<Session> {
    let file = cfg.mapper.map_file.display();
    let want = cfg.mapper.session.as_deref();
    let last = dm.map().current_session().cloned();
    if let Some(s) = last.filter(|s| want.is_none_or(|w| w == s.name)) {
        info!(session = %s.name, id = s.id, first_seq = s.seq_base, "continuing the map's newest session");
        return Ok(s);
    }
    let name = want.unwrap_or(UNNAMED_SESSION);
    if let Some(o) = dm.map().sessions().iter().find(|o| o.name == name) {
        return Err(permanent(format!(
            "map file {file}: session '{name}' is its session {} of {}, not the last one, and a session's frames are contiguous: give this run another name (dejavu up --session NAME, or mapper.session)",
            o.id,
            dm.map().sessions().len()
        )));
    }
    let s = dm
        .start_session(name, unix_ns_now())
        .map_err(|e| anyhow!("map file {file}: starting session '{name}': {e}"))?;
    info!(session = %s.name, id = s.id, first_seq = s.seq_base, "new session");
    Ok(s)
}

/// The keyframe rule of `mapper.keyframes`, its state rebuilt from the last places of
/// `session` (the last place and the steps before it: exactly the state it had when they were
/// stored, docs/algorithms/keyframes.md).
fn start_keyframes(cfg: &Config, map: Option<&DurableMap>, session: Option<&Session>) -> Keyframes {
    let mut k = Keyframes::new(cfg.mapper.keyframe_rule());
    if let (Some(dm), Some(s)) = (map, session)
        && let Some(range) = dm.map().session_range(s.id)
    {
        let from = range.end.saturating_sub(Keyframes::REPLAY).max(range.start);
        for i in from..range.end {
            if let Some(r) = dm.map().record_at(i) {
                k.stored(r.descriptor);
            }
        }
    }
    k
}

/// The map's search (`mapper.index`, the graph's default parameters).
fn index_options(cfg: &Config) -> IndexOptions {
    IndexOptions { kind: cfg.mapper.index, ..IndexOptions::default() }
}

/// The format of a new map file: `mapper.codes` and `mapper.projection`.
fn new_format(cfg: &Config) -> MapFormat {
    MapFormat {
        precision: cfg.mapper.codes,
        projection: cfg.mapper.projection.clone().unwrap_or_default(),
    }
}

/// Logs what opening found of the approximate index (a refused index file is a warning: it
/// was rebuilt from the map file, no place lost).
fn log_index(dm: &DurableMap) {
    match dm.index_report() {
        Some(r) if r.refused.is_some() => warn!("{r}"),
        Some(r) => info!("{r}"),
        None => {}
    }
}

/// Opens an existing map file (refusing a corrupt one, untouched), or returns None when absent.
fn open_existing(cfg: &Config) -> Result<Option<DurableMap>> {
    let path = cfg.mapper.map_file.as_path();
    if !path.exists() {
        return Ok(None);
    }
    // The spec comes from the file's own header; DurableMap::open then refuses a bad header or a
    // corrupt record without modifying the file (docs/MAPFILE.md), so the map is read once.
    // The file keeps its precision; its projection must be the configuration's.
    let refuse =
        || format!("map file {}: refusing to start (the file is left untouched)", path.display());
    let (spec, format, _) =
        MapFile::read_header_info(path).map_err(|e| permanent(format!("{}: {e}", refuse())))?;
    let want = MapFormat { precision: format.precision, ..new_format(cfg) };
    let (dm, report) =
        DurableMap::open_indexed(path, &spec, &want, cfg.mapper.flush, index_options(cfg))
            .map_err(|e| permanent(format!("{}: {e}", refuse())))?;
    info!("{report}");
    log_index(&dm);
    Ok(Some(dm))
}

/// The highest seq of `session` in the map, in the session's own numbering (its frame number).
fn session_last(dm: &DurableMap, session: &Session) -> Option<u64> {
    let (_, last) = dm.map().seq_range()?;
    last.checked_sub(session.seq_base)
}

/// The configured loop-closure rule, its state rebuilt from the stored map (the sequence
/// matcher takes the map's links and replays its last `mapper.replay_frames` frames) before the
/// mapper serves; the links of replayed frames whose loop test never ran are written then.
fn start_rule(cfg: &Config, map: Option<&mut DurableMap>) -> Result<loops::Rule> {
    let mp = &cfg.mapper;
    if mp.matcher == MatcherKind::Sequence && mp.threshold.is_some() {
        warn!(
            "mapper.threshold is set but mapper.matcher = \"sequence\", which calibrates its own \
             decisions: the threshold is not used (set mapper.matcher = \"single\" to use it)"
        );
    }
    // Remember the decisions a restarted mapper may be sent again as duplicates: the frames
    // replayed, and at least what the descriptor history, the extractor's window and the
    // backlog can hold.
    let t = &cfg.transport;
    let resend = t.descriptor_history + t.descriptor_in_flight + mp.max_backlog + mp.search_batch;
    let keep = usize::try_from(mp.replay_frames()).unwrap_or(usize::MAX).min(1 << 20).max(resend);
    let mut rule = loops::Rule::new(mp, keep).map_err(permanent)?;
    if let Some(dm) = map {
        let t0 = std::time::Instant::now();
        let file = mp.map_file.display();
        let (replayed, links) = rule
            .restore(dm.map(), mp.exclude_window, mp.replay_frames())
            .map_err(|e| anyhow!("map file {file}: rebuilding the sequence matcher: {e}"))?;
        let new = rule.take_links();
        dm.add_links(&new)
            .map_err(|e| anyhow!("map file {file}: writing the replayed frames' links: {e}"))?;
        if replayed > 0 {
            info!(
                frames = replayed,
                of = dm.map().len(),
                links,
                new_links = new.len(),
                ms = t0.elapsed().as_secs_f64() * 1e3,
                "sequence matcher state rebuilt from the map's links and last frames"
            );
        }
    }
    Ok(rule)
}

fn run(config: &Path) -> Result<()> {
    let cfg = Config::load(config).map_err(permanent)?;
    check_start(&cfg)?;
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
    let session = match map.as_mut() {
        Some(dm) => Some(enter_session(dm, &cfg)?),
        None => None,
    };
    let rule = start_rule(&cfg, map.as_mut())?;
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
        cfg: cfg.clone(),
    };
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
        let r = ws
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Continue,
                Duration::from_secs(1),
            )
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
    if let Some(d) = m.map.as_mut() {
        d.sync().context("final map sync")?;
    }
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

type ActiveRequest<'a> = iceoryx2::active_request::ActiveRequest<
    dejavu_protocol::Ipc,
    [f32],
    dejavu_protocol::QueryHeader,
    [Match],
    ResponseHeader,
>;

impl Mapper {
    /// The highest seq of this run's session the mapper has decided, in the source's
    /// numbering (what acks carry): the map's last record, or a later frame not stored.
    fn last_seq(&self) -> Option<u64> {
        let stored = session_last(self.map.as_ref()?, self.session.as_ref()?);
        stored.max(self.decided)
    }

    fn send_ack(&self, seq: u64, flags: u32, generation: u32) -> Result<()> {
        let len = self.map.as_ref().map_or(0, |d| d.map().len() as u64);
        let ack = MapAck {
            version: PROTOCOL_VERSION,
            flags,
            seq,
            map_len: len,
            last_seq: self.last_seq().unwrap_or(NO_SEQ),
            generation,
            ..Default::default()
        };
        self.acks_pub.send_copy(ack).map_err(|e| anyhow!("ack publish: {e:?}"))?;
        Ok(())
    }

    fn ack(&self, h: &DescriptorHeader, flags: u32) -> Result<()> {
        self.send_ack(h.seq, flags, h.generation)
    }

    /// Whether every frame the producer sent before `h` is in the map: its predecessor
    /// (`prev_seq`) is at most the map's last seq, or it is the first of a traversal. Seqs
    /// between the two are ones the source skipped. Records are in seq order, so a frame stored
    /// past a missing one would shut that one out for good.
    fn follows_the_map(&self, h: &DescriptorHeader) -> bool {
        h.prev_seq == NO_SEQ || self.last_seq().is_some_and(|l| h.prev_seq <= l)
    }

    /// Refuses `h` (not stored): a frame before it is missing; ingest rewinds on this ack.
    fn refuse_gap(&mut self, h: &DescriptorHeader) -> Result<bool> {
        self.gaps += 1;
        if self.gap_logged != Some(h.generation) {
            self.gap_logged = Some(h.generation);
            warn!(
                seq = h.seq,
                prev_seq = h.prev_seq,
                map_last = ?self.last_seq(),
                "a frame before seq {} is missing (lost in a restart or an overflow): not stored; \
                 asking ingest to send again from the map's end",
                h.seq
            );
        }
        self.ack(h, ACK_GAP)?;
        Ok(true)
    }

    /// Receives the descriptors that have arrived, stores each and acks it (one wake-up for
    /// all), while fewer than `mapper.max_backlog` stored frames wait for their loop test.
    fn store_arrived(&mut self, sub: &dejavu_protocol::ports::DescriptorSubscriber) -> Result<()> {
        let mut any = false;
        while self.pending.len() < self.cfg.mapper.max_backlog
            && let Some(sample) =
                sub.receive().map_err(|e| anyhow!("descriptors receive: {e:?}"))?
        {
            let recv = now_ns();
            any |= self.on_descriptor(sample.user_header(), sample.payload(), recv)?;
        }
        if any {
            self.notify(update_event::ACK);
        }
        // the approximate index takes the batch's places at once, on every core; each stored
        // frame's index_insert stage is its own insert plus its share of that
        if !self.inserted_ns.is_empty() {
            let t0 = now_ns();
            if let Some(Err(e)) = self.map.as_mut().map(DurableMap::index_appended) {
                warn!("approximate index dropped, the map is searched exactly: {e}");
            }
            let share = now_ns().saturating_sub(t0) / self.inserted_ns.len() as u64;
            for ns in self.inserted_ns.drain(..) {
                self.hist.record_ns(Stage::IndexInsert, ns + share);
            }
        }
        Ok(())
    }

    fn serve_queries(&mut self, server: &dejavu_protocol::ports::QueryServer) -> Result<()> {
        while let Some(req) = server.receive().map_err(|e| anyhow!("query receive: {e:?}"))? {
            self.on_query(&req)?;
        }
        Ok(())
    }

    fn notify(&self, id: usize) {
        if let Err(e) = self.updates.notify_with_custom_event_id(EventId::new(id)) {
            warn!("map/updates notify: {e:?}");
        }
    }

    /// Validates and stores one descriptor and acks it; a stored frame joins `pending` for the
    /// loop test. Returns whether an ack was sent (the caller then wakes the extractor).
    /// An ack promises storage (and the fsync under `every_record`), not the loop test: sent
    /// before the search, acks let the extractor go on while the mapper searches.
    fn on_descriptor(&mut self, h: &DescriptorHeader, payload: &[f32], recv: u64) -> Result<bool> {
        let _span = info_span!("descriptor", seq = h.seq).entered();
        if h.check_version().is_ok() && h.is_end_of_stream() {
            if !self.follows_the_map(h) {
                return self.refuse_gap(h);
            }
            // every frame before the end of the stream is answered before it
            let all = std::mem::take(&mut self.pending);
            self.test_loops(all)?;
            self.decide_waiting()?;
            if let Some(d) = self.map.as_mut() {
                d.sync().context("map sync at end of stream")?;
            }
            info!(
                seq = h.seq,
                records = self.map.as_ref().map_or(0, |d| d.map().len()),
                "end of stream"
            );
            self.ack(h, FLAG_END_OF_STREAM | ACK_DURABLE)?;
            return Ok(true);
        }
        if h.layer.as_str() != self.cfg.mapper.layer {
            debug!(layer = %h.layer, "not the mapped layer; ignored");
            return Ok(false);
        }
        self.received += 1;
        let expected = self.map.as_ref().map(|d| d.map().dim());
        if let Err(e) = h.validate(
            payload,
            expected
                .or(Some(h.dim as usize).filter(|&d| d <= self.cfg.transport.max_descriptor_dim)),
        ) {
            self.rejected += 1;
            warn!("descriptor rejected: {e}");
            return Ok(false);
        }
        if self.map.is_none() {
            let spec = MapSpec {
                model: h.model.as_str().to_owned(),
                layer: h.layer.as_str().to_owned(),
                dim: payload.len(),
            };
            let (dm, report) = DurableMap::open_indexed(
                &self.cfg.mapper.map_file,
                &spec,
                &new_format(&self.cfg),
                self.cfg.mapper.flush,
                index_options(&self.cfg),
            )
            .with_context(|| format!("map file {}", self.cfg.mapper.map_file.display()))?;
            info!("{report}");
            log_index(&dm);
            let mut dm = dm;
            self.session = Some(enter_session(&mut dm, &self.cfg)?);
            self.keyframes = start_keyframes(&self.cfg, Some(&dm), self.session.as_ref());
            self.model = spec.model;
            self.map = Some(dm);
        }
        let base = self.session.as_ref().map_or(0, |s| s.seq_base);
        let Some(seq) = base.checked_add(h.seq) else {
            self.rejected += 1;
            warn!(seq = h.seq, base, "descriptor rejected: its seq overflows the session's");
            return Ok(false);
        };
        let Some(dm) = self.map.as_mut() else { return Ok(false) };
        if h.model.as_str() != self.model {
            self.rejected += 1;
            warn!(
                seq = h.seq,
                "descriptor rejected: model '{}' but the map holds '{}'", h.model, self.model
            );
            return Ok(false);
        }
        if let Some(stored) = dm.map().get(seq) {
            let d = distance(stored.descriptor, payload);
            if d > SAME_FRAME_DISTANCE {
                return Err(permanent(format!(
                    "map file {} already holds frame {} of session '{}' (seq {seq}) with another image's descriptor (distance {d:.3}): \
                     this source is not the traversal stored in the map under that session, and its frames would all be \
                     dropped as duplicates; give this run a new session (dejavu up --session NAME) or \
                     a new mapper.map_file (or run the same source again to continue the session)",
                    self.cfg.mapper.map_file.display(),
                    h.seq,
                    self.session.as_ref().map_or(UNNAMED_SESSION, |s| s.name.as_str()),
                )));
            }
            debug!(seq = h.seq, "already in the map (replayed); not appended again, tested again");
            self.duplicates += 1;
            self.ack(h, ACK_DUPLICATE | ACK_DURABLE)?;
            self.pending.push(Pending { h: *h, recv, seq, unstored: None });
            return Ok(true);
        }
        let last = dm.map().seq_range().map(|(_, l)| l);
        let keyframes = self.keyframes.rule() != KeyframeRule::Off;
        if keyframes && last.is_some_and(|l| seq < l) {
            // below the map's end and not stored: decided not to be a keyframe before the
            // places after it were stored (or skipped by its source); sent again after a
            // restart. Acknowledged and tested against the map as it stands now.
            debug!(seq = h.seq, "not stored before (not a keyframe); acknowledged again");
            self.duplicates += 1;
            self.ack(h, ACK_NOT_STORED | ACK_DUPLICATE | ACK_DURABLE)?;
            let unstored = Some(payload.to_vec());
            self.pending.push(Pending { h: *h, recv, seq, unstored });
            return Ok(true);
        }
        if last.is_some_and(|l| seq < l) {
            // below the map's end but never stored: the source skipped it when the map was
            // written; records are in seq order, so it cannot be appended now
            self.rejected += 1;
            warn!(
                seq = h.seq,
                "not stored: the map holds later seqs and this one was skipped by its source before"
            );
            return Ok(false);
        }
        if !self.follows_the_map(h) {
            return self.refuse_gap(h);
        }
        let Some(dm) = self.map.as_mut() else { return Ok(false) };
        // seqs between this frame and the one before it (or the session's end) the source skipped
        let end = last.and_then(|l| l.checked_sub(base)).max(self.decided);
        let after = [h.prev_seq, end.unwrap_or(NO_SEQ)].into_iter().filter(|&s| s != NO_SEQ).max();
        let source_skipped = after.map_or(h.seq, |a| h.seq.saturating_sub(a + 1));
        let durable =
            if self.cfg.mapper.flush == FlushPolicy::EveryRecord { ACK_DURABLE } else { 0 };
        if !self.keyframes.decide(payload).store {
            // too close to the last stored place: loop-tested, acknowledged, not stored (the
            // last place is as durable as a stored frame's ack says)
            if self.decided.is_some_and(|d| h.seq <= d) {
                self.duplicates += 1; // sent again: decided the same way as before
            } else {
                self.skipped += source_skipped;
                self.not_stored += 1;
                self.decided = Some(h.seq);
            }
            self.ack(h, ACK_NOT_STORED | durable)?;
            self.pending.push(Pending { h: *h, recv, seq, unstored: Some(payload.to_vec()) });
            return Ok(true);
        }
        let t0 = now_ns();
        if let Err(e) = dm.insert(seq, h.stamp_ns, payload) {
            self.rejected += 1;
            warn!("descriptor seq {} not stored: {e}", h.seq);
            if matches!(e, dejavu_index::InsertError::File(_)) {
                return Err(anyhow!("map file {}: {e}", self.cfg.mapper.map_file.display()));
            }
            return Ok(false);
        }
        self.inserted_ns.push(now_ns().saturating_sub(t0));
        // the place as the map holds it (its codes), as a restart reads it back
        if let Some(r) = dm.map().get(seq) {
            self.keyframes.stored(r.descriptor);
        }
        self.skipped += source_skipped;
        self.ack(h, durable)?;
        self.pending.push(Pending { h: *h, recv, seq, unstored: None });
        Ok(true)
    }

    /// The loop test of stored frames ([`loops::Rule::decide`], one pass over the map), then per
    /// frame its decision (a closure, or a rejected candidate) and its stage latencies. Each
    /// frame's search stage is the batch's search time: that is how long it waited for it.
    fn test_loops(&mut self, pending: Vec<Pending>) -> Result<()> {
        if pending.is_empty() {
            return Ok(());
        }
        let Some(dm) = self.map.as_mut() else { return Ok(()) };
        let frames: Vec<loops::Frame<'_>> = pending
            .iter()
            .map(|p| loops::Frame { seq: p.seq, unstored: p.unstored.as_deref() })
            .collect();
        let t1 = now_ns();
        let found = self.rule.decide(dm.map(), &frames, self.cfg.mapper.exclude_window);
        let search_ns = now_ns().saturating_sub(t1);
        match found {
            Ok(found) => {
                let mut headers = std::mem::take(&mut self.awaiting);
                headers.extend(pending.iter().map(|p| (p.h, t1)));
                self.publish(&found, &headers)?;
                // keep the headers of the frames still waiting for their decision (the first
                // of each seq: a duplicate's comes later); `waiting` is in the order the frames
                // were decided, not always by seq (a frame not stored, sent again after a
                // restart, follows the replay's last frames), and at most 2 x lookahead long
                let waiting = self.rule.waiting();
                let base = self.session.as_ref().map_or(0, |s| s.seq_base);
                for (h, tested) in headers {
                    let seq = base + h.seq;
                    if waiting.contains(&seq)
                        && !self.awaiting.iter().any(|(a, _)| base + a.seq == seq)
                    {
                        self.awaiting.push((h, tested));
                    }
                }
            }
            Err(e) => warn!(
                first = pending.first().map(|p| p.seq),
                frames = pending.len(),
                "loop test: {e}"
            ),
        }
        for p in &pending {
            let h = &p.h;
            self.hist.record_ns(Stage::Search, search_ns);
            // stages stamped upstream, carried in the header
            self.hist.record_ns(Stage::Decode, h.decode_ns);
            if h.frame_publish_ns > 0 {
                self.hist.record_ns(Stage::FramePublish, h.frame_publish_ns);
            }
            let (queue_wait, transport) = dejavu_telemetry::split_transport(
                h.frame_sent_ns,
                h.extractor_idle_ns,
                h.frame_received_ns,
            );
            self.hist.record_ns(Stage::QueueWait, queue_wait);
            self.hist.record_ns(Stage::Transport, transport);
            self.hist.record_ns(Stage::Preprocess, h.preprocess_ns);
            self.hist.record_ns(Stage::Forward, h.forward_ns);
            if h.prev_publish_ns > 0 {
                self.hist.record_ns(Stage::DescriptorPublish, h.prev_publish_ns);
            }
            self.hist.record_frame(p.recv);
        }
        Ok(())
    }

    /// Decides and publishes the frames still waiting for the sequence matcher's look-ahead,
    /// with the lines as they are: at the end of the stream and when the mapper stops.
    fn decide_waiting(&mut self) -> Result<()> {
        let Some(dm) = self.map.as_ref() else { return Ok(()) };
        let last = self.rule.flush(dm.map());
        let headers = std::mem::take(&mut self.awaiting);
        self.publish(&last, &headers)
    }

    /// Writes the links of the decisions made (accepted closures) to the map file, then
    /// publishes each decision (a closure, or a rejected candidate) with its frame's header
    /// stamps (`headers`: those of the frames they may be for, with their loop test's time),
    /// recording each frame's end-to-end latency and its look-ahead wait. A decision with no
    /// header is a replayed frame's (a restart's replay ended before its look-ahead came): it
    /// is published only when the frame's descriptor came again, as a duplicate from the
    /// extractor's history (a frame waiting when the mapper was killed), and not otherwise
    /// (the mapper stopped or saw the end of the stream after it, and decided it then).
    fn publish(
        &mut self,
        found: &[LoopClosure],
        headers: &[(DescriptorHeader, u64)],
    ) -> Result<()> {
        let links = self.rule.take_links();
        let Some(dm) = self.map.as_mut() else { return Ok(()) };
        // the accepted closures' links go to the map file before the closures are published
        if let Err(e) = dm.add_links(&links) {
            let file = self.cfg.mapper.map_file.display();
            if matches!(e, dejavu_index::InsertError::File(_)) {
                return Err(anyhow!("map file {file}: writing {} links: {e}", links.len()));
            }
            warn!("map file {file}: links not stored: {e}");
        }
        let base = self.session.as_ref().map_or(0, |s| s.seq_base);
        let mut any_candidate = false;
        for d in found {
            let Some((h, tested)) = headers.iter().find(|(h, _)| base + h.seq == d.query_seq)
            else {
                // a frame of the replay whose look-ahead came after the restart: published when
                // its descriptor comes again (the extractor's history), else it was before
                debug!(seq = d.query_seq, "replayed frame decided: not sent again, not published");
                continue;
            };
            let c = LoopClosure {
                query_stamp_ns: h.stamp_ns,
                frame_sent_ns: h.frame_sent_ns,
                sent_ns: now_ns(),
                layer: Name::truncated(h.layer.as_str()),
                ..*d
            };
            if c.is_accepted() {
                self.closures_pub.send_copy(c).map_err(|e| anyhow!("closure publish: {e:?}"))?;
                self.closures += 1;
                info!(
                    query = c.query_seq,
                    matched = c.match_seq,
                    cross_session = c.cross_session(),
                    distance = c.distance,
                    confidence = c.confidence,
                    "loop closure"
                );
                self.notify(update_event::CLOSURE);
            } else {
                self.candidates_pub
                    .send_copy(c)
                    .map_err(|e| anyhow!("candidate publish: {e:?}"))?;
                self.candidates += 1;
                any_candidate = true;
                debug!(query = c.query_seq, matched = ?c.matched(), status = c.status_name(), "no loop closure");
            }
            let now = now_ns();
            self.hist.record_ns(Stage::EndToEnd, now.saturating_sub(h.frame_sent_ns));
            self.hist.record_ns(Stage::Lookahead, now.saturating_sub(*tested));
        }
        if any_candidate {
            self.notify(update_event::CANDIDATE);
        }
        Ok(())
    }

    /// The map's statistics, and with `stages` (a Stats query) the per-stage latency
    /// summaries: each walks its histogram's buckets (about a quarter of a millisecond for all
    /// of them on a 2-core VM, as long as a query's search), so a k-NN answer carries none.
    fn stats(&self, stages: bool) -> (MapStats, Vec<dejavu_protocol::StageStat>) {
        let (frames, dim, first, last, layer) = match &self.map {
            Some(d) => {
                let (f, l) = d.map().seq_range().unwrap_or((0, 0));
                (d.map().len() as u64, d.map().dim() as u32, f, l, d.map().spec().layer.clone())
            }
            None => (0, 0, 0, 0, self.cfg.mapper.layer.clone()),
        };
        let s = MapStats {
            frames,
            closures: self.closures,
            rejected: self.rejected,
            received: self.received,
            dim,
            first_seq: first,
            last_seq: last,
            frames_per_s: self.hist.frames_per_second().unwrap_or(0.0),
            model: Name::truncated(&self.model),
            layer: Name::truncated(&layer),
            duplicates: self.duplicates,
            gaps: self.gaps,
            skipped: self.skipped,
            not_stored: self.not_stored,
            ..Default::default()
        };
        if !stages {
            return (s, Vec::new());
        }
        (s, self.hist.summaries().into_iter().map(Into::into).collect())
    }

    fn on_query(&mut self, req: &ActiveRequest<'_>) -> Result<()> {
        let q = *req.user_header();
        let t0 = now_ns();
        let result: Result<Vec<Match>, (u32, String)> = (|| {
            q.check_version().map_err(|e| (status::VERSION, e.to_string()))?;
            let kind = QueryKind::from_code(q.kind)
                .ok_or((status::BAD_REQUEST, format!("unknown query kind {}", q.kind)))?;
            if kind == QueryKind::Stats {
                return Ok(Vec::new());
            }
            if q.k == 0 || q.k > self.cfg.mapper.k_max {
                return Err((
                    status::BAD_REQUEST,
                    format!("k = {} must be 1..={} (mapper.k_max)", q.k, self.cfg.mapper.k_max),
                ));
            }
            let Some(dm) = self.map.as_ref() else {
                return Err((status::UNKNOWN_SEQ, format!("the map is empty; no seq {}", q.seq)));
            };
            let found = match kind {
                QueryKind::BySeq => dm
                    .map()
                    .knn_by_seq(q.seq, q.k as usize, self.cfg.mapper.exclude_window)
                    .map_err(|e| (status::UNKNOWN_SEQ, e.to_string()))?,
                _ => {
                    let d = req.payload();
                    if d.len() != dm.map().dim() {
                        return Err((
                            status::WRONG_DIM,
                            format!(
                                "descriptor has {} values, the map holds {}-d descriptors",
                                d.len(),
                                dm.map().dim()
                            ),
                        ));
                    }
                    if let Some(i) = d.iter().position(|v| !v.is_finite()) {
                        return Err((
                            status::NOT_FINITE,
                            format!("descriptor value {i} is not finite"),
                        ));
                    }
                    dm.map()
                        .knn_by_descriptor(d, q.k as usize)
                        .map_err(|e| (status::BAD_REQUEST, e.to_string()))?
                }
            };
            Ok(found
                .into_iter()
                .map(|m| Match {
                    seq: m.seq,
                    stamp_ns: m.timestamp_ns,
                    distance: m.distance,
                    _pad: 0,
                })
                .collect())
        })();
        if q.kind != QueryKind::Stats.code() {
            self.hist.record_ns(Stage::Search, now_ns() - t0);
        }
        let (stats, stages) = self.stats(q.kind == QueryKind::Stats.code());
        let (mut header, matches) = match result {
            Ok(v) => (ResponseHeader::ok(), v),
            Err((code, msg)) => {
                warn!("query {:?} seq {} refused: {msg}", q.kind, q.seq);
                (ResponseHeader::error(code, &msg), Vec::new())
            }
        };
        header.stats = stats;
        header.stage_count = stages.len().min(header.stages.len()) as u32;
        for (slot, s) in header.stages.iter_mut().zip(stages) {
            *slot = s;
        }
        let mut resp =
            req.loan_slice_uninit(matches.len()).map_err(|e| anyhow!("loan response: {e:?}"))?;
        *resp.user_header_mut() = header;
        let resp = resp.write_from_fn(|i| matches.get(i).copied().unwrap_or_default());
        if let Err(e) = resp.send() {
            warn!("response not delivered (client gone?): {e:?}");
        }
        self.notify(update_event::RESPONSE);
        Ok(())
    }
}
