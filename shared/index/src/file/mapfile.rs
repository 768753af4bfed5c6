//! The map file on disk: loading it (read-only, or for appending with the torn tail saved and
//! cut off), creating it atomically, and appending records under the flush policy. Recovery
//! rules: `docs/MAPFILE.md`.

use std::fmt;
use std::fs::{File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use super::codec::{
    FORMAT_VERSION, FORMAT_VERSION_3, Header, LINK_LEN, LINK_TAG, MAX_SESSION_ENTRY, MIN_ENTRY,
    PLACE_TAG, SESSION_HEAD, SESSION_TAG, check_spec, decode_link, decode_record, decode_session,
    encode_header, encode_links, encode_record, encode_session, read_full, read_header,
    record_len_as, record_len_in, session_entry_len, valid_entry_at,
};
use super::durable::DurableMap;
use super::error::{MapFileError, io_err};
use super::flush::{FlushPolicy, Flusher};
use crate::format::{MapFormat, Precision};
use crate::link::Link;
use crate::map::{Map, MapSpec};
use crate::session::{Session, UNNAMED_SESSION};

/// The bytes dropped from the end of a file because they did not form valid records (a record
/// torn by a crash, or unsynced records lost in a power cut).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TornTail {
    /// File offset of the first dropped byte (= the end of the last good record).
    pub offset: u64,
    /// Number of bytes dropped.
    pub bytes: u64,
    /// Where the dropped bytes were saved before the file was truncated (only when opened for writing).
    pub saved_to: Option<PathBuf>,
}

/// What opening or loading a map file found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadReport {
    /// The file.
    pub path: PathBuf,
    /// True when the file did not exist and was created.
    pub created: bool,
    /// Creation time stored in the header (ns since the Unix epoch).
    pub created_unix_ns: u64,
    /// Valid records loaded.
    pub records: usize,
    /// Links between places loaded (link entries).
    pub links: usize,
    /// The file's format version.
    pub version: u32,
    /// How the file stores its values (precision, projection).
    pub format: MapFormat,
    /// Bytes dropped from the end, if any.
    pub torn_tail: Option<TornTail>,
}

impl fmt::Display for LoadReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.created {
            write!(f, "created map file {}", self.path.display())?;
        } else {
            write!(
                f,
                "loaded {} records and {} links from map file {}",
                self.records,
                self.links,
                self.path.display()
            )?;
        }
        if let Some(t) = &self.torn_tail {
            write!(f, "; dropped a torn tail of {} bytes at offset {}", t.bytes, t.offset)?;
            if let Some(p) = &t.saved_to {
                write!(f, " (saved to {})", p.display())?;
            }
        }
        Ok(())
    }
}

/// Reads header and records from `file`, `file_len` bytes long; never writes. Returns the map,
/// the header, the end offset of the last good record and the torn tail (not yet saved or
/// truncated). Memory is bounded by `file_len`: records are only reserved for as far as the
/// file's length backs them (see `docs/LIMITS.md`).
fn load_from<R: Read + Seek>(
    file: &mut R,
    file_len: u64,
    path: &Path,
    want: Option<(&MapSpec, &MapFormat)>,
) -> Result<(Map, Header, u64, Option<TornTail>), MapFileError> {
    file.seek(SeekFrom::Start(0)).map_err(io_err(path, "seek"))?;
    let header = read_header(file, path)?;
    if let Some((want, want_format)) = want {
        check_spec(&header, want, want_format, path)?;
    }
    let precision = header.format.precision;
    let mut map = Map::with_precision(header.spec.clone(), precision)
        .map_err(|e| MapFileError::BadHeader { path: path.to_path_buf(), reason: e.to_string() })?;
    // the search structure is built once, by the caller, when every record is in
    map.deferred = true;
    let version = header.version;
    let rlen = record_len_in(version, header.spec.dim, precision);
    let body = file_len.saturating_sub(header.len as u64);
    if version < FORMAT_VERSION_3 {
        // before sessions: every record is one session's
        map.push_session(Session {
            id: 0,
            name: UNNAMED_SESSION.to_owned(),
            start_unix_ns: header.created_unix_ns,
            seq_base: 0,
        })
        .map_err(|e| MapFileError::BadHeader { path: path.to_path_buf(), reason: e.to_string() })?;
    }
    if body == 0 {
        let end = header.len as u64;
        return Ok((map, header, end, None));
    }
    map.reserve(usize::try_from(body / rlen as u64).unwrap_or(0));
    // Never a record buffer larger than the file (a header's dim is only trusted as far as the
    // file's own size backs it): a record longer than the rest of the file is a torn tail.
    let buf_len = rlen.min(usize::try_from(body).unwrap_or(usize::MAX)).max(MAX_SESSION_ENTRY);
    let mut reader = io::BufReader::with_capacity(rlen.clamp(1 << 16, 1 << 22), &mut *file);
    let mut buf = vec![0u8; buf_len];
    let mut values = Vec::with_capacity(header.spec.dim);
    let mut offset = header.len as u64;
    let mut index = 0u64;
    // The first bad entry (offset, record index, reason).
    let mut first_bad: Option<(u64, u64, String)> = None;
    loop {
        let entry = if version < FORMAT_VERSION_3 {
            read_old_record(&mut reader, &mut buf, rlen)
        } else {
            read_entry(&mut reader, &mut buf, rlen, version)
        }
        .map_err(io_err(path, "read record"))?;
        let corrupt = |reason: String, valid_before: usize| MapFileError::Corrupt {
            path: path.to_path_buf(),
            index,
            offset,
            reason,
            valid_before,
        };
        let len = match entry {
            Next::End => break,
            Next::Bad(reason) => {
                first_bad = Some((offset, index, reason));
                break;
            }
            Next::Record(len) => {
                let Some(rec) = buf.get(..len) else { break };
                match decode_record(rec, version, precision, &mut values) {
                    None => {
                        first_bad = Some((offset, index, "checksum mismatch".to_owned()));
                        break;
                    }
                    Some(_) if version >= FORMAT_VERSION_3 && map.sessions().is_empty() => {
                        return Err(corrupt("a record before any session entry".into(), 0));
                    }
                    Some((session, seq, ts)) => {
                        map.append_in(session, seq, ts, &values)
                            .map_err(|e| corrupt(e.to_string(), map.len()))?;
                        index += 1;
                    }
                }
                len
            }
            Next::Session(len) => {
                match buf.get(..len).and_then(decode_session) {
                    None => {
                        first_bad = Some((offset, index, "session entry checksum mismatch".into()));
                        break;
                    }
                    Some(sess) => map
                        .push_session(sess)
                        .map_err(|e| corrupt(format!("session entry: {e}"), map.len()))?,
                }
                len
            }
            Next::Link => {
                match buf.get(..LINK_LEN).and_then(decode_link) {
                    None => {
                        first_bad = Some((offset, index, "link entry checksum mismatch".into()));
                        break;
                    }
                    Some(link) => map
                        .add_links(&[link])
                        .map_err(|e| corrupt(format!("link entry: {e}"), map.len()))?,
                }
                LINK_LEN
            }
        };
        offset += len as u64;
    }
    if let Some((bad_offset, bad_index, reason)) = &first_bad
        && valid_entry_after(file, *bad_offset, file_len, version, rlen)
            .map_err(io_err(path, "read record"))?
    {
        // A valid record after a bad one: corruption in the middle, not a torn tail.
        return Err(MapFileError::Corrupt {
            path: path.to_path_buf(),
            index: *bad_index,
            offset: *bad_offset,
            reason: reason.clone(),
            valid_before: map.len(),
        });
    }
    let good_end = first_bad.as_ref().map_or(offset, |b| b.0);
    let torn = (good_end < file_len).then(|| TornTail {
        offset: good_end,
        bytes: file_len - good_end,
        saved_to: None,
    });
    Ok((map, header, good_end, torn))
}

/// What the next bytes of the record stream hold.
enum Next {
    /// The file ends here.
    End,
    /// A place record of this many bytes, in the buffer (its checksum not yet checked).
    Record(usize),
    /// A session entry of this many bytes, in the buffer (its checksum not yet checked).
    Session(usize),
    /// A link entry ([`LINK_LEN`] bytes), in the buffer (its checksum not yet checked).
    Link,
    /// Something that is no entry (incomplete, unknown tag).
    Bad(String),
}

/// Reads one fixed-length record of a version 1 or 2 file.
fn read_old_record(r: &mut impl io::Read, buf: &mut [u8], rlen: usize) -> io::Result<Next> {
    let Some(rec) = buf.get_mut(..rlen) else {
        return Ok(Next::Bad("incomplete record: the file ends inside it".into()));
    };
    Ok(match read_full(r, rec)? {
        0 => Next::End,
        got if got < rlen => Next::Bad(format!("incomplete record: {got} of {rlen} bytes")),
        _ => Next::Record(rlen),
    })
}

/// Reads one entry (place record, session entry or, from version 4 on, link entry) of a
/// version 3 or 4 file.
fn read_entry(
    r: &mut impl io::Read,
    buf: &mut [u8],
    rlen: usize,
    version: u32,
) -> io::Result<Next> {
    let Some(tag) = buf.get_mut(..4) else { return Ok(Next::Bad("buffer".into())) };
    match read_full(r, tag)? {
        0 => return Ok(Next::End),
        got if got < 4 => return Ok(Next::Bad(format!("incomplete entry: {got} bytes"))),
        _ => {}
    }
    let (want, session) = if buf.get(..4) == Some(&PLACE_TAG[..]) {
        (rlen, false)
    } else if buf.get(..4) == Some(&LINK_TAG[..]) && version >= FORMAT_VERSION {
        let rest = buf.get_mut(4..LINK_LEN).unwrap_or_default();
        let got = read_full(r, rest)?;
        if got < LINK_LEN - 4 {
            return Ok(Next::Bad(format!(
                "incomplete link entry: {} of {LINK_LEN} bytes",
                4 + got
            )));
        }
        return Ok(Next::Link);
    } else if buf.get(..4) == Some(&SESSION_TAG[..]) {
        let head = buf.get_mut(4..SESSION_HEAD).unwrap_or_default();
        let got = read_full(r, head)?;
        if got < head.len() {
            return Ok(Next::Bad(format!("incomplete session entry: {} bytes", 4 + got)));
        }
        match session_entry_len(buf) {
            Some(l) => (l, true),
            None => return Ok(Next::Bad("session entry with a name over the limit".into())),
        }
    } else {
        return Ok(Next::Bad(format!(
            "unknown entry tag {:02x?}",
            buf.get(..4).unwrap_or_default()
        )));
    };
    let from = if session { SESSION_HEAD } else { 4 };
    let Some(rest) = buf.get_mut(from..want) else {
        return Ok(Next::Bad("entry longer than the file".into()));
    };
    let got = read_full(r, rest)?;
    if got < rest.len() {
        return Ok(Next::Bad(format!("incomplete entry: {} of {want} bytes", from + got)));
    }
    Ok(if session { Next::Session(want) } else { Next::Record(want) })
}

/// Whether any valid record (or, from version 3 on, session or link entry) starts after the bad
/// entry at `bad`: then the bad bytes are corruption in the middle, not a torn tail. Version 1
/// and 2 records sit at fixed offsets; later versions' entries are looked for at every byte
/// (only on this error path), in windows, so memory stays bounded.
fn valid_entry_after<R: Read + Seek>(
    file: &mut R,
    bad: u64,
    file_len: u64,
    version: u32,
    rlen: usize,
) -> io::Result<bool> {
    let mut values = Vec::new();
    if version < FORMAT_VERSION_3 {
        if bad.saturating_add(2 * rlen as u64) > file_len {
            return Ok(false);
        }
        let mut buf = vec![0u8; rlen];
        let mut at = bad + rlen as u64;
        while at + rlen as u64 <= file_len {
            file.seek(SeekFrom::Start(at))?;
            if read_full(file, &mut buf)? == rlen
                && decode_record(&buf, version, Precision::F32, &mut values).is_some()
            {
                return Ok(true);
            }
            at += rlen as u64;
        }
        return Ok(false);
    }
    if bad.saturating_add(1 + MIN_ENTRY as u64) > file_len {
        return Ok(false);
    }
    const WINDOW: usize = 1 << 20;
    let longest = rlen.max(MAX_SESSION_ENTRY);
    let backed = usize::try_from(file_len - bad).unwrap_or(usize::MAX);
    let mut buf = vec![0u8; (WINDOW + longest).min(backed)];
    let mut at = bad + 1;
    while at < file_len {
        file.seek(SeekFrom::Start(at))?;
        let got = read_full(file, &mut buf)?;
        let window = buf.get(..got).unwrap_or_default();
        let starts = got.min(WINDOW);
        if (0..starts).any(|i| valid_entry_at(window, i, rlen, version)) {
            return Ok(true);
        }
        at += starts as u64;
        if got < buf.len() {
            break;
        }
    }
    Ok(false)
}

/// [`load_from`] without a wanted spec, with its report: what the read-only loaders return.
fn load_read_only<R: Read + Seek>(
    file: &mut R,
    file_len: u64,
    path: &Path,
) -> Result<(Map, LoadReport), MapFileError> {
    let (mut map, header, _, torn_tail) = load_from(file, file_len, path, None)?;
    map.deferred = false;
    map.rebuild_screen();
    let records = map.len();
    let report = LoadReport {
        path: path.to_path_buf(),
        created: false,
        created_unix_ns: header.created_unix_ns,
        records,
        links: map.links().len(),
        version: header.version,
        format: header.format,
        torn_tail,
    };
    Ok((map, report))
}

/// What [`MapFile::merge`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Merged {
    /// Records in the new file.
    pub records: usize,
    /// What the second file's seqs were shifted up by (0: they all came after the first's).
    pub seq_shift: u64,
    /// The second file's sessions renamed because the first has their name: (old, new).
    pub renamed: Vec<(String, String)>,
}

/// Refuses to write a new map file over an existing one.
fn refuse_existing(to: &Path) -> Result<(), MapFileError> {
    if to.exists() {
        return Err(MapFileError::Io {
            path: to.to_path_buf(),
            op: "create",
            source: io::Error::new(io::ErrorKind::AlreadyExists, "the new map file exists"),
        });
    }
    Ok(())
}

/// Now, in ns since the Unix epoch (0 before it).
pub(crate) fn unix_ns_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// Syncs the folder holding `path`, so that a file created or renamed in it survives a power
/// loss.
fn sync_dir(path: &Path) -> Result<(), MapFileError> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    File::open(dir).and_then(|d| d.sync_all()).map_err(io_err(dir, "fsync directory"))
}

/// An open map file, for appending (owned by a [`DurableMap`], which is the way to open one and
/// write to it). Holds an exclusive advisory lock on the file while open.
pub struct MapFile {
    path: PathBuf,
    file: File,
    policy: FlushPolicy,
    spec: MapSpec,
    precision: Precision,
    created_unix_ns: u64,
    end: u64,
    unsynced: u32,
    buf: Vec<u8>,
    poisoned: Option<String>,
    flusher: Option<Flusher>,
}

impl fmt::Debug for MapFile {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("MapFile")
            .field("path", &self.path)
            .field("policy", &self.policy)
            .field("spec", &self.spec)
            .field("end", &self.end)
            .finish()
    }
}

impl MapFile {
    /// Reads a map file without modifying it (no lock, no truncation): for inspection tools.
    /// A torn tail is reported, not removed; a bad header or a corrupt record is an error.
    pub fn load(path: impl AsRef<Path>) -> Result<(Map, LoadReport), MapFileError> {
        let path = path.as_ref();
        let mut file = File::open(path).map_err(io_err(path, "open"))?;
        let file_len = file.metadata().map_err(io_err(path, "stat"))?.len();
        load_read_only(&mut file, file_len, path)
    }

    /// Reads a map file image held in memory, as [`MapFile::load`] reads a file (a torn tail is
    /// reported, a bad header or a corrupt record is an error); `path` names it in errors.
    pub fn load_bytes(
        bytes: &[u8],
        path: impl AsRef<Path>,
    ) -> Result<(Map, LoadReport), MapFileError> {
        load_read_only(&mut io::Cursor::new(bytes), bytes.len() as u64, path.as_ref())
    }

    /// Reads only the header of the map file at `path` (model, layer, dim), without modifying
    /// it: what a writer that learns its spec from the file passes to [`DurableMap::open`].
    pub fn read_spec(path: impl AsRef<Path>) -> Result<MapSpec, MapFileError> {
        Ok(Self::read_header_info(path)?.0)
    }

    /// Reads only the header of the map file at `path`: its spec, its format (precision,
    /// projection) and its version, without modifying it.
    pub fn read_header_info(
        path: impl AsRef<Path>,
    ) -> Result<(MapSpec, MapFormat, u32), MapFileError> {
        let path = path.as_ref();
        let mut file = File::open(path).map_err(io_err(path, "open"))?;
        let h = read_header(&mut file, path)?;
        Ok((h.spec, h.format, h.version))
    }

    /// Writes the records of the map file `from` (any version this build reads, such as the
    /// first) into a new file `to` in the current version, with `format` (a precision other than
    /// the old file's rounds the values; the projection id is recorded as given). `from` is
    /// never modified; `to` must not exist. A torn tail of `from` is not copied. Returns the
    /// records written.
    pub fn migrate(
        from: impl AsRef<Path>,
        to: impl AsRef<Path>,
        format: &MapFormat,
    ) -> Result<usize, MapFileError> {
        let (from, to) = (from.as_ref(), to.as_ref());
        let (old, _) = Self::load(from)?;
        refuse_existing(to)?;
        let (mut new, _) = DurableMap::open_with(to, old.spec(), format, FlushPolicy::Never)?;
        new.copy_from(&old, from, |_| true, 0)?;
        new.sync()?;
        Ok(new.map().len())
    }

    /// Writes the records of the map file `from` (any version this build reads) into a new
    /// file `to` of the current version, with the same format, leaving out the sessions whose
    /// names are in `drop_sessions` (each must be in the file) and the torn tail, if any.
    /// `from` is never modified; `to` must not exist. Sessions keep their names, times and
    /// seqs (a version 1 or 2 file's records become one session,
    /// [`UNNAMED_SESSION`](crate::UNNAMED_SESSION)). Returns the records written and what
    /// loading `from` found.
    pub fn compact(
        from: impl AsRef<Path>,
        to: impl AsRef<Path>,
        drop_sessions: &[String],
    ) -> Result<(usize, LoadReport), MapFileError> {
        let (from, to) = (from.as_ref(), to.as_ref());
        let (old, report) = Self::load(from)?;
        for name in drop_sessions {
            if !old.sessions().iter().any(|s| &s.name == name) {
                return Err(MapFileError::NoSuchSession {
                    path: from.to_path_buf(),
                    name: name.clone(),
                    known: old.sessions().iter().map(|s| s.name.clone()).collect(),
                });
            }
        }
        refuse_existing(to)?;
        let (mut new, _) =
            DurableMap::open_with(to, old.spec(), &report.format, FlushPolicy::Never)?;
        new.copy_from(&old, from, |s| !drop_sessions.contains(&s.name), 0)?;
        new.sync()?;
        Ok((new.map().len(), report))
    }

    /// Writes the map files `a` then `b` into a new file `to` (current version): `a`'s
    /// sessions, then `b`'s, each with its records, names (a name `a` has too gets the suffix
    /// `-2`, `-3`, ...), times and seqs, `b`'s seqs shifted up by the same amount when they do
    /// not all come after `a`'s last (so that the map's seqs increase). Refuses two files of
    /// another model, layer, dim, projection or precision, naming both. Neither input is
    /// modified; `to` must not exist.
    pub fn merge(
        a: impl AsRef<Path>,
        b: impl AsRef<Path>,
        to: impl AsRef<Path>,
    ) -> Result<Merged, MapFileError> {
        let (a, b, to) = (a.as_ref(), b.as_ref(), to.as_ref());
        let (ma, ra) = Self::load(a)?;
        let (mb, rb) = Self::load(b)?;
        let differ = |field: &'static str, x: String, y: String| MapFileError::MergeMismatch {
            a: a.to_path_buf(),
            b: b.to_path_buf(),
            field,
            in_a: x,
            in_b: y,
        };
        let (sa, sb) = (ma.spec(), mb.spec());
        if sa.model != sb.model {
            return Err(differ("model", sa.model.clone(), sb.model.clone()));
        }
        if sa.layer != sb.layer {
            return Err(differ("layer", sa.layer.clone(), sb.layer.clone()));
        }
        if sa.dim != sb.dim {
            return Err(differ("dim", sa.dim.to_string(), sb.dim.to_string()));
        }
        if ra.format.projection != rb.format.projection {
            return Err(differ(
                "projection",
                ra.format.projection_text().to_owned(),
                rb.format.projection_text().to_owned(),
            ));
        }
        if ra.format.precision != rb.format.precision {
            return Err(differ(
                "precision",
                ra.format.precision.to_string(),
                rb.format.precision.to_string(),
            ));
        }
        refuse_existing(to)?;
        let (mut new, _) = DurableMap::open_with(to, sa, &ra.format, FlushPolicy::Never)?;
        new.copy_from(&ma, a, |_| true, 0)?;
        // b's first seq (its first session's) must come after a's last
        let b_first = mb.sessions().first().map(|s| s.seq_base).unwrap_or(0);
        let shift = match ma.seq_range() {
            Some((_, last)) if b_first <= last => last + 1 - b_first,
            _ => 0,
        };
        let renamed = new.copy_from(&mb, b, |_| true, shift)?;
        new.sync()?;
        Ok(Merged { records: new.map().len(), seq_shift: shift, renamed })
    }

    /// Opens the map file at `path` for appending, creating it (with its header) when absent.
    ///
    /// An existing file must have this format's magic and version and a header whose model,
    /// layer and dim equal `spec`; otherwise the error names the file and both values, and the
    /// file is not modified. Its records are loaded into the returned [`Map`]. A torn tail
    /// (bytes after the last good record with no valid record after them) is copied to
    /// `<path>.torn-<unix-ns>` and then cut off, and reported in the [`LoadReport`]; a corrupt
    /// record followed by a valid one is an error and the file is left as it is.
    pub(crate) fn open(
        path: impl AsRef<Path>,
        spec: &MapSpec,
        format: &MapFormat,
        policy: FlushPolicy,
    ) -> Result<(MapFile, Map, LoadReport), MapFileError> {
        let path = path.as_ref();
        if let FlushPolicy::EveryN(0) | FlushPolicy::Interval(Duration::ZERO) = policy {
            return Err(MapFileError::BadHeader {
                path: path.to_path_buf(),
                reason: format!("flush policy {policy} is not allowed"),
            });
        }
        let created = match path.try_exists() {
            Ok(true) => false,
            Ok(false) => {
                create_file(path, spec, format)?;
                true
            }
            Err(e) => {
                return Err(MapFileError::Io { path: path.to_path_buf(), op: "stat", source: e });
            }
        };
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .map_err(io_err(path, "open for writing"))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                return Err(MapFileError::Locked { path: path.to_path_buf() });
            }
            Err(std::fs::TryLockError::Error(e)) => {
                return Err(MapFileError::Io { path: path.to_path_buf(), op: "lock", source: e });
            }
        }
        let file_len = file.metadata().map_err(io_err(path, "stat"))?.len();
        let (map, header, good_end, mut torn_tail) =
            load_from(&mut file, file_len, path, Some((spec, format)))?;
        if let Some(t) = torn_tail.as_mut() {
            t.saved_to = Some(save_tail(&mut file, path, t)?);
            file.set_len(good_end).map_err(io_err(path, "truncate torn tail"))?;
            file.sync_all().map_err(io_err(path, "fsync after truncation"))?;
        }
        file.seek(SeekFrom::Start(good_end)).map_err(io_err(path, "seek to end"))?;
        let flusher = match policy {
            FlushPolicy::Interval(every) => Some(Flusher::start(
                file.try_clone().map_err(io_err(path, "clone handle for the flusher"))?,
                every,
            )),
            _ => None,
        };
        let records = map.len();
        let report = LoadReport {
            path: path.to_path_buf(),
            created,
            created_unix_ns: header.created_unix_ns,
            records,
            links: map.links().len(),
            version: header.version,
            format: header.format.clone(),
            torn_tail,
        };
        let mf = MapFile {
            path: path.to_path_buf(),
            file,
            policy,
            spec: spec.clone(),
            precision: format.precision,
            created_unix_ns: header.created_unix_ns,
            end: good_end,
            unsynced: 0,
            buf: Vec::with_capacity(record_len_as(spec.dim, format.precision)),
            poisoned: None,
            flusher,
        };
        Ok((mf, map, report))
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }
    /// The flush policy in force.
    pub fn policy(&self) -> FlushPolicy {
        self.policy
    }
    /// Current file length in bytes (header plus whole records).
    pub fn len_bytes(&self) -> u64 {
        self.end
    }
    /// Creation time stored in the header (ns since the Unix epoch): with the path, what
    /// identifies this file to the index saved beside it.
    pub fn created_unix_ns(&self) -> u64 {
        self.created_unix_ns
    }

    /// Appends one record and applies the flush policy; when this returns `Ok` the record is
    /// acknowledged (see `docs/MAPFILE.md` for what that guarantees under each policy). The
    /// caller validates the record first ([`Map::check_append`]), as [`DurableMap::insert`] does.
    /// A failed write is undone (the file is cut back to its last record boundary).
    pub(crate) fn append(
        &mut self,
        session: u32,
        seq: u64,
        timestamp_ns: u64,
        descriptor: &[f32],
    ) -> Result<(), MapFileError> {
        if descriptor.len() != self.spec.dim {
            return Err(MapFileError::Mismatch {
                path: self.path.clone(),
                field: "dim",
                in_file: self.spec.dim.to_string(),
                in_config: descriptor.len().to_string(),
            });
        }
        let mut buf = std::mem::take(&mut self.buf);
        encode_record(&mut buf, self.precision, session, seq, timestamp_ns, descriptor);
        let written = self.write_entry(&buf, "append record");
        self.buf = buf;
        written?;
        match self.policy {
            FlushPolicy::EveryRecord => self.sync()?,
            FlushPolicy::EveryN(n) => {
                self.unsynced += 1;
                if self.unsynced >= n {
                    self.sync()?;
                }
            }
            FlushPolicy::Interval(_) => {
                if let Some(f) = &self.flusher {
                    f.mark_dirty();
                }
            }
            FlushPolicy::Never => {}
        }
        Ok(())
    }

    /// Appends link entries (checked by the caller, [`Map::check_links`]) with one `write(2)`,
    /// and applies the flush policy to them: `every_record` syncs them before this returns;
    /// `every_n` leaves them to the sync after the next N-th record; `interval` to the
    /// flusher's next sync; `never` to the clean close.
    pub(crate) fn append_links(&mut self, links: &[Link]) -> Result<(), MapFileError> {
        if links.is_empty() {
            return Ok(());
        }
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        encode_links(&mut buf, links);
        let written = self.write_entry(&buf, "append link entries");
        self.buf = buf;
        written?;
        match self.policy {
            FlushPolicy::EveryRecord => self.sync()?,
            FlushPolicy::Interval(_) => {
                if let Some(f) = &self.flusher {
                    f.mark_dirty();
                }
            }
            FlushPolicy::EveryN(_) | FlushPolicy::Never => {}
        }
        Ok(())
    }

    /// Appends a session entry (checked by the caller, [`Map::check_session`]) and syncs it,
    /// whatever the policy: a restarted writer must find the session its records name.
    pub(crate) fn append_session(&mut self, session: &Session) -> Result<(), MapFileError> {
        self.write_entry(&encode_session(session), "append session entry")?;
        self.sync()
    }

    /// Writes one whole entry at the end; a failed write is undone (the file is cut back to
    /// its last entry boundary).
    fn write_entry(&mut self, bytes: &[u8], op: &'static str) -> Result<(), MapFileError> {
        if let Some(reason) = &self.poisoned {
            return Err(MapFileError::Poisoned { path: self.path.clone(), reason: reason.clone() });
        }
        self.take_flusher_error()?;
        if let Err(e) = self.file.write_all(bytes) {
            // Undo a partial write so that the file still ends on a record boundary.
            let undo = self
                .file
                .set_len(self.end)
                .and_then(|()| self.file.seek(SeekFrom::Start(self.end)).map(|_| ()));
            if let Err(u) = undo {
                self.poisoned = Some(format!(
                    "write failed ({e}) and truncating back to {} failed ({u})",
                    self.end
                ));
                return Err(MapFileError::Io { path: self.path.clone(), op, source: e });
            }
            return Err(MapFileError::NotWritten { path: self.path.clone(), op, source: e });
        }
        self.end += bytes.len() as u64;
        Ok(())
    }

    /// Forces every appended record to stable storage now (`fdatasync`).
    pub fn sync(&mut self) -> Result<(), MapFileError> {
        self.file.sync_data().map_err(io_err(&self.path, "fsync"))?;
        self.unsynced = 0;
        self.take_flusher_error()
    }

    fn take_flusher_error(&self) -> Result<(), MapFileError> {
        if let Some(msg) = self.flusher.as_ref().and_then(Flusher::take_error) {
            return Err(MapFileError::Io {
                path: self.path.clone(),
                op: "background fsync",
                source: io::Error::other(msg),
            });
        }
        Ok(())
    }
}

impl Drop for MapFile {
    fn drop(&mut self) {
        self.flusher.take();
        // Clean close: whatever the policy, put the records on stable storage.
        let _ = self.file.sync_data();
    }
}

/// Creates a new map file holding only its header, atomically: the header is written and synced
/// to a temporary file that is then hard-linked to `path` (which fails if `path` appeared in the
/// meantime, so an existing file is never replaced).
fn create_file(path: &Path, spec: &MapSpec, format: &MapFormat) -> Result<(), MapFileError> {
    let header = encode_header(spec, format, unix_ns_now(), path)?;
    let mut tmp_name = path.as_os_str().to_owned();
    tmp_name.push(format!(".creating-{}", std::process::id()));
    let tmp = PathBuf::from(tmp_name);
    let result = (|| {
        // private: a map holds every frame's descriptor (docs/SECURITY.md)
        let mut f = OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&tmp)
            .map_err(io_err(&tmp, "create"))?;
        f.write_all(&header).map_err(io_err(&tmp, "write header"))?;
        f.sync_all().map_err(io_err(&tmp, "fsync"))?;
        match std::fs::hard_link(&tmp, path) {
            Ok(()) => Ok(()),
            // Someone created it first: fine, it is opened and validated like any existing file.
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => Ok(()),
            Err(e) => Err(MapFileError::Io { path: path.to_path_buf(), op: "create", source: e }),
        }
    })();
    let _ = std::fs::remove_file(&tmp);
    result?;
    sync_dir(path)
}

/// Copies the torn tail to a side file next to the map, synced, before it is cut off.
fn save_tail(file: &mut File, path: &Path, t: &TornTail) -> Result<PathBuf, MapFileError> {
    let mut name = path.as_os_str().to_owned();
    name.push(format!(".torn-{}", unix_ns_now()));
    let side = PathBuf::from(name);
    let mut out = OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&side)
        .map_err(io_err(&side, "create"))?;
    file.seek(SeekFrom::Start(t.offset)).map_err(io_err(path, "seek"))?;
    let copied =
        io::copy(&mut file.take(t.bytes), &mut out).map_err(io_err(&side, "copy torn tail"))?;
    if copied != t.bytes {
        return Err(MapFileError::Io {
            path: side,
            op: "copy torn tail",
            source: io::Error::other(format!("copied {copied} of {} bytes", t.bytes)),
        });
    }
    out.sync_all().map_err(io_err(&side, "fsync"))?;
    sync_dir(&side)?;
    Ok(side)
}
