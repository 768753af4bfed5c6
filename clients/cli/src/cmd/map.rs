//! `dejavu map info FILE | merge A B --out C | compact FILE [--out NEW] [--drop-session NAME]`:
//! the map file offline (docs/MAPFILE.md): what it holds, session by session; two maps made one;
//! a map rewritten without its torn tail (and, when asked, without whole sessions). Nothing
//! here modifies an input file, except `compact` without `--out`, which replaces the file by
//! its compacted copy while holding its lock (refused while a mapper has it open).

use std::fmt::Write as _;
use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use dejavu_index::{
    GraphPrecision, IndexFileState, Map, MapFile, StampGaps, index_file_state, index_path,
};

use super::up::utc_stamp;

#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub command: MapCommand,
}

#[derive(clap::Subcommand)]
pub enum MapCommand {
    /// What a map file holds: format, model, layer, dim, size, its records and links, the
    /// approximate index saved beside it, and each session with its record count, seq range and
    /// start time.
    Info {
        /// The map file.
        file: PathBuf,
    },
    /// Writes the sessions of A, then those of B, into a new file C, and both files' links.
    /// Refuses maps of another model, layer, dim, projection or precision. B's seqs (its links'
    /// with them) are shifted up when they do not all come after A's (so that the map's seqs
    /// increase); a session name A has too gets `-2`.
    Merge {
        /// The first map file (its sessions come first).
        a: PathBuf,
        /// The second map file.
        b: PathBuf,
        /// The new map file (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
    /// Rewrites a map file in the current format, leaving out only its torn tail (bytes no
    /// record was acknowledged for) and the sessions `--drop-session` names (with the links
    /// that touch their places). Migrates a map of an older format version (a version 1 or 2
    /// map's records become one session, `unnamed`).
    Compact {
        /// The map file.
        file: PathBuf,
        /// Write the compacted map here (must not exist) and leave FILE as it is. Without it
        /// FILE is replaced (under its lock: refused while a mapper uses it).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Leave out the records of the session of this name (repeat for several). Nothing acknowledged is
        /// dropped unless named here.
        #[arg(long = "drop-session", value_name = "NAME")]
        drop_session: Vec<String>,
    },
}

pub fn run(a: Args) -> Result<()> {
    match a.command {
        MapCommand::Info { file } => {
            print!("{}", info(&file)?);
            Ok(())
        }
        MapCommand::Merge { a, b, out } => {
            let m = MapFile::merge(&a, &b, &out)?;
            println!(
                "merged {} and {} into {}: {} records",
                a.display(),
                b.display(),
                out.display(),
                m.records
            );
            if m.seq_shift > 0 {
                println!("seqs of {} shifted up by {}", b.display(), m.seq_shift);
            }
            for (old, new) in &m.renamed {
                println!("session '{old}' of {} renamed '{new}'", b.display());
            }
            Ok(())
        }
        MapCommand::Compact { file, out, drop_session } => compact(&file, out, &drop_session),
    }
}

fn stamp(unix_ns: u64) -> String {
    utc_stamp(unix_ns / 1_000_000_000)
}

/// The `map info` text of `file`.
pub fn info(file: &Path) -> Result<String> {
    let (map, report) = MapFile::load(file)?;
    let size = std::fs::metadata(file).with_context(|| format!("stat {}", file.display()))?.len();
    let spec = map.spec();
    let mut s = String::new();
    let _ = writeln!(s, "map file       {}", file.display());
    let _ = writeln!(s, "format version {}", report.version);
    let _ = writeln!(s, "file size      {size} bytes");
    let _ = writeln!(s, "created        {}", stamp(report.created_unix_ns));
    let _ = writeln!(s, "model          {}", spec.model);
    let _ = writeln!(s, "layer          {}", spec.layer);
    let _ = writeln!(s, "dim            {}", spec.dim);
    let _ = writeln!(s, "precision      {}", report.format.precision);
    let _ = writeln!(s, "projection     {}", report.format.projection_text());
    let range = map.seq_range().map_or("none".to_owned(), |(a, b)| format!("{a}..={b}"));
    let _ = writeln!(s, "records        {} (seqs {range})", map.len());
    let _ = writeln!(
        s,
        "links          {} (places joined by the sequence matcher's accepted closures)",
        map.links().len()
    );
    let _ = writeln!(s, "index file     {}", index_line(&map, report.created_unix_ns, file));
    if let Some(t) = &report.torn_tail {
        let _ = writeln!(
            s,
            "torn tail      {} bytes at offset {} (no acknowledged record; `dejavu map compact` drops it)",
            t.bytes, t.offset
        );
    }
    let _ = writeln!(s, "sessions       {}", map.sessions().len());
    // the name column as wide as the longest name (session names are up to 64 bytes)
    let w = map.sessions().iter().map(|x| x.name.len()).max().unwrap_or(0).max(28);
    let _ = writeln!(
        s,
        "  id  {:<w$}  started               records  seqs                 stamp period  missing",
        "name"
    );
    for sess in map.sessions() {
        let rows = map.session_range(sess.id).unwrap_or(0..0);
        let n = rows.len();
        let seqs = session_seqs(&map, rows);
        let (period, missing) = stamp_columns(map.stamp_gaps(sess.id));
        let _ = writeln!(
            s,
            "  {:>2}  {:<w$}  {}  {n:>7}  {seqs:<19}  {period:>12}  {missing:>7}",
            sess.id,
            sess.name,
            stamp(sess.start_unix_ns)
        );
    }
    let _ = writeln!(
        s,
        "(stamp period: the median step between stored stamps; missing: the frames those steps say \
         were never stored, counting for capture stamps such as a bag's or a video's, \
         docs/algorithms/sequence.md, \"Frames known to be dropped\")"
    );
    Ok(s)
}

/// What the approximate index saved beside the map file holds, or why a mapper would rebuild it.
fn index_line(map: &Map, created: u64, file: &Path) -> String {
    let index = index_path(file);
    match index_file_state(map, created, &index) {
        IndexFileState::Absent => {
            "none (a mapper that searches the map approximately builds the graph on open)".into()
        }
        IndexFileState::Refused(why) => {
            format!("{}: refused, {why} (a mapper rebuilds it from the map file)", index.display())
        }
        IndexFileState::Saved(i) => {
            let vectors = match i.precision {
                Some(GraphPrecision::I8) => format!("8-bit codes (scale {:.1})", i.scale),
                Some(p) => format!("{p} vectors"),
                None => "vectors of an unknown precision".into(),
            };
            let dim = if i.graph_dim == i.dim {
                format!("{}-d", i.dim)
            } else {
                format!("{}-d (the first of {})", i.graph_dim, i.dim)
            };
            format!(
                "{}: {} places, {dim} {vectors}, M {} ef_construction {}, {:.1} MB",
                index.display(),
                i.places,
                i.connectivity,
                i.expansion_add,
                i.bytes as f64 / 1e6
            )
        }
    }
}

/// A session's stamp period (ms) and the frames its stamps say were never stored.
fn stamp_columns(gaps: Option<StampGaps>) -> (String, String) {
    match gaps {
        Some(StampGaps { period_ns: Some(p), missing }) => {
            (format!("{:.1} ms", p as f64 / 1e6), missing.to_string())
        }
        _ => ("-".into(), "-".into()),
    }
}

fn session_seqs(map: &Map, rows: std::ops::Range<usize>) -> String {
    let first = map.record_at(rows.start).map(|r| r.seq);
    let last = rows.end.checked_sub(1).and_then(|i| map.record_at(i)).map(|r| r.seq);
    match (first, last) {
        (Some(a), Some(b)) if !rows.is_empty() => format!("{a}..={b}"),
        _ => "none".to_owned(),
    }
}

fn compact(file: &Path, out: Option<PathBuf>, drop_sessions: &[String]) -> Result<()> {
    if let Some(out) = out {
        let (n, report) = MapFile::compact(file, &out, drop_sessions)?;
        println!(
            "{}: {n} of {} records written to {}",
            file.display(),
            report.records,
            out.display()
        );
        return Ok(());
    }
    // in place: under the file's lock, into a new file in the same folder, renamed over it
    let lock = File::options()
        .read(true)
        .write(true)
        .open(file)
        .with_context(|| format!("map file {}: open", file.display()))?;
    match lock.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => bail!(
            "map file {}: locked by another process (a mapper is using it); stop it, or give --out",
            file.display()
        ),
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(anyhow!("map file {}: lock: {e}", file.display()));
        }
    }
    let mut tmp = file.as_os_str().to_owned();
    tmp.push(format!(".compact-{}", std::process::id()));
    let tmp = PathBuf::from(tmp);
    let result = MapFile::compact(file, &tmp, drop_sessions);
    let (n, report) = match result {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e.into());
        }
    };
    std::fs::rename(&tmp, file)
        .with_context(|| format!("rename {} over {}", tmp.display(), file.display()))?;
    if let Some(dir) = file.parent().filter(|d| !d.as_os_str().is_empty()) {
        let _ = File::open(dir).and_then(|d| d.sync_all());
    }
    // the approximate index saved beside it describes the old file: rebuilt at the next open
    let index = index_path(file);
    let mut meta = index.as_os_str().to_owned();
    meta.push(".meta");
    let _ = std::fs::remove_file(&index);
    let _ = std::fs::remove_file(PathBuf::from(meta));
    drop(lock);
    println!("{}: compacted, {n} of {} records kept", file.display(), report.records);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use dejavu_index::{DurableMap, FlushPolicy, IndexKind, IndexOptions, MapFormat, MapSpec};

    fn line(out: &str) -> &str {
        out.lines().find(|l| l.starts_with("index file")).expect("an index file line")
    }

    #[test]
    fn map_info_shows_the_saved_graph_or_why_a_mapper_rebuilds_it() {
        let dir = tempfile::tempdir().expect("tempdir");
        let file = dir.path().join("m.djm");
        let spec = MapSpec { model: "m".into(), layer: "l".into(), dim: 8 };
        let opts = IndexOptions { kind: IndexKind::Approximate, ..IndexOptions::default() };
        let fmt = MapFormat::default();
        {
            let (mut dm, _) =
                DurableMap::open_indexed(&file, &spec, &fmt, FlushPolicy::Never, opts)
                    .expect("open");
            for s in 0..100u64 {
                let d: Vec<f32> = (0..8).map(|i| ((s * 8 + i) as f32 * 0.37).sin()).collect();
                dm.insert(s, 0, &d).expect("insert");
            }
            dm.sync().expect("sync saves the graph");
        }
        let out = info(&file).expect("info");
        let l = line(&out);
        assert!(l.contains("m.djm.index: 100 places, 8-d 8-bit codes (scale"), "{l}");
        assert!(l.contains("M 16 ef_construction 128"), "{l}");
        // a damaged index file: what a mapper will do about it
        let index = index_path(&file);
        let mut bytes = std::fs::read(&index).expect("index");
        bytes[0] ^= 0xff;
        std::fs::write(&index, &bytes).expect("damage");
        let out = info(&file).expect("info");
        let l = line(&out);
        assert!(l.contains("refused, checksum mismatch") && l.contains("rebuilds it"), "{l}");
        // none at all
        std::fs::remove_file(&index).expect("rm");
        let mut meta = index.into_os_string();
        meta.push(".meta");
        std::fs::remove_file(meta).expect("rm meta");
        let out = info(&file).expect("info");
        assert!(line(&out).starts_with("index file     none"), "{out}");
    }
}
