//! Reading a map file: the header, every entry in order (records, sessions, links), and the
//! recovery rules of `docs/MAPFILE.md` (a torn tail reported, a corrupt entry before a valid
//! one refused).

use std::fmt;
use std::io::{self, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use super::codec::{
    FORMAT_VERSION, FORMAT_VERSION_3, Header, LINK_LEN, LINK_TAG, MAX_SESSION_ENTRY, MIN_ENTRY,
    PLACE_TAG, SESSION_HEAD, SESSION_TAG, check_spec, decode_link, decode_record, decode_session,
    read_full, read_header, record_len_in, session_entry_len, valid_entry_at,
};
use super::error::{MapFileError, io_err};
use crate::format::{MapFormat, Precision};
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
pub(super) fn load_from<R: Read + Seek>(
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
pub(super) fn load_read_only<R: Read + Seek>(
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
