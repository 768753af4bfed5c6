//! What the mapper does before it serves: refusing what can never work, opening the map file,
//! entering this run's session, and rebuilding the keyframe rule and the loop-closure rule from
//! the stored map.

use std::path::Path;

use anyhow::{Result, anyhow};
use dejavu_config::{Config, MatcherKind};
use dejavu_index::{
    DurableMap, IndexOptions, InsertError, Link, MapFile, MapFileError, MapFormat, Session,
    UNNAMED_SESSION,
};
use dejavu_sequence::Keyframes;
use tracing::{info, warn};

use crate::{loops, permanent};

/// A write past the process's file-size limit (`RLIMIT_FSIZE`) raises SIGXFSZ, whose default
/// action ends the process: caught instead, the write fails (`EFBIG`) like one to a full disk,
/// and the mapper holds what it could not write ([`crate::held`]).
pub(crate) fn catch_file_size_signal() -> Result<()> {
    let seen = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGXFSZ, seen)
        .map(drop)
        .map_err(|e| anyhow!("catching SIGXFSZ: {e}"))
}

/// Refuses, before any descriptor, what can never work: more search threads than CPUs, a map
/// folder that is missing, not a folder or not writable, a map file that cannot be written.
pub(crate) fn check_start(cfg: &Config) -> Result<()> {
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

/// Now, in ns since the Unix epoch.
pub(crate) fn unix_ns_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// The session this run stores its frames in (`mapper.session`, docs/MAPFILE.md, Sessions):
/// the map's newest session when it has that name (a restarted mapper continues it) or when no
/// name is configured; a new session otherwise (named `unnamed` when no name is configured).
/// A name of an older map session is refused: a session's frames are contiguous in the map.
pub(crate) fn enter_session(dm: &mut DurableMap, cfg: &Config) -> Result<Session> {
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
    let s = dm.start_session(name, unix_ns_now()).map_err(|e| {
        anyhow::Error::new(e).context(format!("map file {file}: starting session '{name}'"))
    })?;
    info!(session = %s.name, id = s.id, first_seq = s.seq_base, "new session");
    Ok(s)
}

/// The keyframe rule of `mapper.keyframes`, its state rebuilt from the last places of
/// `session` (the last place and the steps before it: exactly the state it had when they were
/// stored, docs/algorithms/keyframes.md).
pub(crate) fn start_keyframes(
    cfg: &Config,
    map: Option<&DurableMap>,
    session: Option<&Session>,
) -> Keyframes {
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

/// The map's search (`mapper.index` and `[mapper.graph]`).
pub(crate) fn index_options(cfg: &Config) -> IndexOptions {
    IndexOptions { kind: cfg.mapper.index, params: cfg.mapper.graph.params() }
}

/// The format of a new map file: `mapper.codes` and `mapper.projection`.
pub(crate) fn new_format(cfg: &Config) -> MapFormat {
    MapFormat {
        precision: cfg.mapper.codes,
        projection: cfg.mapper.projection.clone().unwrap_or_default(),
    }
}

/// Logs what opening found of the approximate index (a refused index file is a warning: it
/// was rebuilt from the map file, no place lost).
pub(crate) fn log_index(dm: &DurableMap) {
    match dm.index_report() {
        Some(r) if r.refused.is_some() => warn!("{r}"),
        Some(r) => info!("{r}"),
        None => {}
    }
}

/// Opens an existing map file (refusing a corrupt one, untouched), or returns None when absent.
pub(crate) fn open_existing(cfg: &Config) -> Result<Option<DurableMap>> {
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
pub(crate) fn session_last(dm: &DurableMap, session: &Session) -> Option<u64> {
    let (_, last) = dm.map().seq_range()?;
    last.checked_sub(session.seq_base)
}

/// Links the map file refused to take, with its refusal: what the mapper holds
/// ([`crate::held`]).
pub(crate) type Unwritten = (Vec<Link>, MapFileError);

/// The configured loop-closure rule, its state rebuilt from the stored map (the sequence
/// matcher takes the map's links and replays its last `mapper.replay_frames` frames) before the
/// mapper serves; the links of replayed frames whose loop test never ran are written then, or
/// returned when the map file refuses them.
pub(crate) fn start_rule(
    cfg: &Config,
    map: Option<&mut DurableMap>,
) -> Result<(loops::Rule, Option<Unwritten>)> {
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
    let mut unwritten = None;
    if let Some(dm) = map {
        let t0 = std::time::Instant::now();
        let file = mp.map_file.display();
        let (replayed, links) = rule
            .restore(dm.map(), mp.exclude_window, mp.replay_frames())
            .map_err(|e| anyhow!("map file {file}: rebuilding the sequence matcher: {e}"))?;
        let new = rule.take_links();
        match dm.add_links(&new) {
            Ok(()) => {}
            Err(InsertError::File(e @ MapFileError::NotWritten { .. })) => {
                unwritten = Some((new.clone(), e));
            }
            Err(e) => {
                return Err(anyhow!("map file {file}: writing the replayed frames' links: {e}"));
            }
        }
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
    Ok((rule, unwritten))
}
