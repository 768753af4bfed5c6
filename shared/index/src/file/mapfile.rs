//! The map file open for appending: creating it atomically, opening it (the torn tail saved
//! and cut off), appending entries under the flush policy, a failed write undone. Reading is
//! `load.rs`, whole-file rewrites `rewrite.rs`; the rules are `docs/MAPFILE.md`.

use std::fmt;
use std::fs::{File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use super::codec::{
    encode_header, encode_links, encode_record, encode_session, read_header, record_len_as,
};
use super::error::{MapFileError, io_err};
use super::flush::{FlushPolicy, Flusher};
use super::load::{LoadReport, TornTail, load_from, load_read_only};
use crate::format::{MapFormat, Precision};
use crate::link::Link;
use crate::map::{Map, MapSpec};
use crate::session::Session;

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

/// An open map file, for appending (owned by a [`DurableMap`](super::DurableMap), which is the way to open one and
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
    /// it: what a writer that learns its spec from the file passes to [`DurableMap::open`](super::DurableMap::open).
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
