//! The durable map file: an append-only file of checksummed records behind a checksummed
//! header. The format, the recovery rules and what each flush policy guarantees are specified in
//! `docs/MAPFILE.md`; this module is the one implementation of that document.

use std::fmt;
use std::fs::{File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use crate::ann::IndexOptions;
use crate::format::{MapFormat, Precision};
use crate::indexfile::{self, IndexReport, index_path};
use crate::map::{Map, MapError, MapSpec};

/// First 8 bytes of every map file.
pub const MAGIC: [u8; 8] = *b"DJVUMAP\0";
/// The format version this code writes (and the only one it opens for writing).
pub const FORMAT_VERSION: u32 = 2;
/// The previous version (f32 records, no precision or projection in the header): read by
/// [`MapFile::load`] and [`MapFile::migrate`], refused by [`DurableMap::open`].
pub const FORMAT_VERSION_1: u32 = 1;
/// Fixed part of the header: magic, version, header length, dim, record length, created.
const FIXED_HEADER: usize = 8 + 4 + 4 + 4 + 4 + 8;
/// Longest header accepted (precision, then model, layer and projection names of at most
/// u16::MAX bytes each).
const MAX_HEADER: usize = FIXED_HEADER + 4 + 3 * (2 + u16::MAX as usize) + 4;

/// Bytes of one record of `dim` f32 values: seq, timestamp, values, CRC-32C.
pub fn record_len(dim: usize) -> usize {
    record_len_as(dim, Precision::F32)
}

/// Bytes of one record of `dim` values stored at `precision`.
pub fn record_len_as(dim: usize, precision: Precision) -> usize {
    8 + 8 + precision.bytes() * dim + 4
}

/// When appended records are forced to stable storage (fsync). Every policy writes each record
/// to the OS (one `write`) before `append` returns, so an acknowledged record always survives a
/// crash of the process; the policies differ in what survives a power loss or kernel crash.
/// See `docs/MAPFILE.md` for the exact guarantees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum FlushPolicy {
    /// fsync (`fdatasync`) every record before `append` returns. Text form `every_record`.
    EveryRecord,
    /// fsync after every N-th record (N >= 1). Text form `every_n:N`.
    EveryN(u32),
    /// fsync, from a background thread, at most this long after a record was appended. Text form `interval:MSms`.
    Interval(Duration),
    /// Never fsync while running (the OS writes back when it decides); fsync on close. Text form `never`.
    Never,
}

impl fmt::Display for FlushPolicy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::EveryRecord => write!(f, "every_record"),
            Self::EveryN(n) => write!(f, "every_n:{n}"),
            Self::Interval(d) => write!(f, "interval:{}ms", d.as_millis()),
            Self::Never => write!(f, "never"),
        }
    }
}

/// A flush policy text that could not be parsed.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error(
    "invalid flush policy {text:?}: expected every_record, every_n:N (N >= 1), interval:MSms (MS >= 1) or never"
)]
pub struct FlushPolicyParseError {
    /// The rejected text.
    pub text: String,
}

impl FromStr for FlushPolicy {
    type Err = FlushPolicyParseError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = || FlushPolicyParseError { text: s.to_owned() };
        let t = s.trim();
        match t {
            "every_record" => return Ok(Self::EveryRecord),
            "never" => return Ok(Self::Never),
            _ => {}
        }
        if let Some(n) = t.strip_prefix("every_n:") {
            let n: u32 = n.trim().parse().map_err(|_| err())?;
            return if n == 0 { Err(err()) } else { Ok(Self::EveryN(n)) };
        }
        if let Some(ms) = t.strip_prefix("interval:") {
            let ms = ms.trim();
            let ms = ms.strip_suffix("ms").unwrap_or(ms).trim();
            let ms: u64 = ms.parse().map_err(|_| err())?;
            return if ms == 0 {
                Err(err())
            } else {
                Ok(Self::Interval(Duration::from_millis(ms)))
            };
        }
        Err(err())
    }
}

impl TryFrom<String> for FlushPolicy {
    type Error = FlushPolicyParseError;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<FlushPolicy> for String {
    fn from(p: FlushPolicy) -> String {
        p.to_string()
    }
}

/// Errors of the map file. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum MapFileError {
    /// An I/O operation failed.
    #[error("map file {path}: {op}: {source}")]
    Io { path: PathBuf, op: &'static str, source: io::Error },
    /// The file does not start with the map file magic.
    #[error(
        "map file {path}: not a dejavu map file (first bytes {found:02x?}, expected {MAGIC:02x?}); refusing to use or overwrite it"
    )]
    NotAMapFile { path: PathBuf, found: Vec<u8> },
    /// The file's format version is not one this build reads.
    #[error("map file {path}: format version {found}, this build reads version {FORMAT_VERSION}")]
    UnsupportedVersion { path: PathBuf, found: u32 },
    /// The file has an older format version, which this build reads but no longer appends to.
    #[error(
        "map file {path}: format version {found}, this build appends to version {FORMAT_VERSION} only; migrate it to a new file with `cargo run --release -p dejavu-index --example migrate-map -- {path} NEW_FILE` and point mapper.map_file at NEW_FILE (the file was not modified)"
    )]
    OldVersion { path: PathBuf, found: u32 },
    /// The header is malformed or fails its checksum.
    #[error("map file {path}: bad header: {reason}; refusing to use or overwrite it")]
    BadHeader { path: PathBuf, reason: String },
    /// The header describes other descriptors than the configuration asks for.
    #[error(
        "map file {path}: {field} is {in_file} in the file but {in_config} in the configuration; use another map file or fix the configuration (the file was not modified)"
    )]
    Mismatch { path: PathBuf, field: &'static str, in_file: String, in_config: String },
    /// A record before the end of the file is corrupt (a valid record follows it), or a record
    /// with a valid checksum holds an invalid value.
    #[error(
        "map file {path}: record {index} at byte {offset} is corrupt ({reason}); {valid_before} valid records before it; refusing to start (the file was not modified)"
    )]
    Corrupt { path: PathBuf, index: u64, offset: u64, reason: String, valid_before: usize },
    /// Another process holds the file's lock.
    #[error("map file {path}: locked by another process (another mapper is using it)")]
    Locked { path: PathBuf },
    /// A previous write failed and the file could not be restored to its last record boundary.
    #[error(
        "map file {path}: unusable after a failed write that could not be undone ({reason}); reopen it to recover"
    )]
    Poisoned { path: PathBuf, reason: String },
}

fn io_err<'a>(path: &'a Path, op: &'static str) -> impl FnOnce(io::Error) -> MapFileError + 'a {
    move |source| MapFileError::Io { path: path.to_path_buf(), op, source }
}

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
            write!(f, "loaded {} records from map file {}", self.records, self.path.display())?;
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

struct Header {
    spec: MapSpec,
    format: MapFormat,
    version: u32,
    created_unix_ns: u64,
    len: usize,
}

fn encode_header(
    spec: &MapSpec,
    format: &MapFormat,
    created_unix_ns: u64,
    path: &Path,
) -> Result<Vec<u8>, MapFileError> {
    let bad = |reason: String| MapFileError::BadHeader { path: path.to_path_buf(), reason };
    let model = spec.model.as_bytes();
    let layer = spec.layer.as_bytes();
    let model_len = u16::try_from(model.len()).map_err(|_| {
        bad(format!("model name is {} bytes, at most {} allowed", model.len(), u16::MAX))
    })?;
    let layer_len = u16::try_from(layer.len()).map_err(|_| {
        bad(format!("layer name is {} bytes, at most {} allowed", layer.len(), u16::MAX))
    })?;
    let dim = u32::try_from(spec.dim)
        .map_err(|_| bad(format!("dim {} does not fit in 32 bits", spec.dim)))?;
    let projection = format.projection.as_bytes();
    let projection_len = u16::try_from(projection.len()).map_err(|_| {
        bad(format!("projection id is {} bytes, at most {} allowed", projection.len(), u16::MAX))
    })?;
    let rec = u32::try_from(record_len_as(spec.dim, format.precision))
        .map_err(|_| bad(format!("dim {} gives records over 4 GiB", spec.dim)))?;
    let len = FIXED_HEADER + 4 + 2 + model.len() + 2 + layer.len() + 2 + projection.len() + 4;
    let mut h = Vec::with_capacity(len);
    h.extend_from_slice(&MAGIC);
    h.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    h.extend_from_slice(&(len as u32).to_le_bytes());
    h.extend_from_slice(&dim.to_le_bytes());
    h.extend_from_slice(&rec.to_le_bytes());
    h.extend_from_slice(&created_unix_ns.to_le_bytes());
    h.extend_from_slice(&format.precision.code().to_le_bytes());
    h.extend_from_slice(&model_len.to_le_bytes());
    h.extend_from_slice(model);
    h.extend_from_slice(&layer_len.to_le_bytes());
    h.extend_from_slice(layer);
    h.extend_from_slice(&projection_len.to_le_bytes());
    h.extend_from_slice(projection);
    let crc = crc32c::crc32c(&h);
    h.extend_from_slice(&crc.to_le_bytes());
    Ok(h)
}

/// Little-endian field reader over a byte slice; `None` past the end.
struct Cursor<'a>(&'a [u8]);
impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let (a, b) = (self.0.get(..n)?, self.0.get(n..)?);
        self.0 = b;
        Some(a)
    }
    fn u16(&mut self) -> Option<u16> {
        Some(u16::from_le_bytes(self.take(2)?.try_into().ok()?))
    }
    fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }
    fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }
}

/// Reads exactly `buf.len()` bytes unless the file ends first; returns the number read.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(buf.get_mut(got..).unwrap_or_default()) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

fn read_header(file: &mut impl Read, path: &Path) -> Result<Header, MapFileError> {
    let bad = |reason: String| MapFileError::BadHeader { path: path.to_path_buf(), reason };
    let mut fixed = [0u8; FIXED_HEADER];
    let n = read_full(file, &mut fixed).map_err(io_err(path, "read header"))?;
    let found = fixed.get(..n.min(8)).unwrap_or_default();
    if found != MAGIC.get(..found.len()).unwrap_or_default() {
        return Err(MapFileError::NotAMapFile { path: path.to_path_buf(), found: found.to_vec() });
    }
    if n < 12 {
        return Err(bad(format!("file is {n} bytes long, shorter than the header")));
    }
    let mut c = Cursor(fixed.get(8..).unwrap_or_default());
    let version = c.u32().unwrap_or(0);
    if version != FORMAT_VERSION && version != FORMAT_VERSION_1 {
        return Err(MapFileError::UnsupportedVersion { path: path.to_path_buf(), found: version });
    }
    if n < FIXED_HEADER {
        return Err(bad(format!("file is {n} bytes long, shorter than the header")));
    }
    let len = c.u32().unwrap_or(0) as usize;
    if !(FIXED_HEADER + 8..=MAX_HEADER).contains(&len) {
        return Err(bad(format!("header length field {len} out of range")));
    }
    let mut h = fixed.to_vec();
    h.resize(len, 0);
    let rest = h.get_mut(FIXED_HEADER..).unwrap_or_default();
    let got = read_full(file, rest).map_err(io_err(path, "read header"))?;
    if got < rest.len() {
        return Err(bad(format!("file ends inside the {len}-byte header")));
    }
    let (body, crc) = h.split_at(len - 4);
    let stored = u32::from_le_bytes(crc.try_into().unwrap_or_default());
    let computed = crc32c::crc32c(body);
    if stored != computed {
        return Err(bad(format!(
            "header checksum {stored:08x} does not match its content ({computed:08x})"
        )));
    }
    let mut c = Cursor(body.get(16..).unwrap_or_default());
    let dim = c.u32().unwrap_or(0) as usize;
    let rec = c.u32().unwrap_or(0) as usize;
    let created_unix_ns = c.u64().unwrap_or(0);
    let precision = if version == FORMAT_VERSION_1 {
        Precision::F32
    } else {
        let code = c.u32().ok_or_else(|| bad("header ends before the precision".to_owned()))?;
        Precision::from_code(code)
            .ok_or_else(|| bad(format!("precision code {code} is not 1 (f32) or 2 (f16)")))?
    };
    let mut text = |what: &str| -> Result<String, MapFileError> {
        let l = c.u16().ok_or_else(|| bad(format!("header ends before the {what} name")))? as usize;
        let b = c.take(l).ok_or_else(|| bad(format!("header ends inside the {what} name")))?;
        String::from_utf8(b.to_vec()).map_err(|_| bad(format!("{what} name is not UTF-8")))
    };
    let model = text("model")?;
    let layer = text("layer")?;
    let projection = if version == FORMAT_VERSION_1 { String::new() } else { text("projection")? };
    if !c.0.is_empty() {
        return Err(bad(format!("{} unexpected bytes at the end of the header", c.0.len())));
    }
    if dim == 0 || rec != record_len_as(dim, precision) {
        return Err(bad(format!(
            "dim {dim}, precision {precision} and record length {rec} disagree"
        )));
    }
    Ok(Header {
        spec: MapSpec { model, layer, dim },
        format: MapFormat { precision, projection },
        version,
        created_unix_ns,
        len,
    })
}

fn check_spec(
    found: &Header,
    want: &MapSpec,
    want_format: &MapFormat,
    path: &Path,
) -> Result<(), MapFileError> {
    if found.version != FORMAT_VERSION {
        return Err(MapFileError::OldVersion { path: path.to_path_buf(), found: found.version });
    }
    let (found, format) = (&found.spec, &found.format);
    let mismatch = |field, a: String, b: String| MapFileError::Mismatch {
        path: path.to_path_buf(),
        field,
        in_file: a,
        in_config: b,
    };
    if found.model != want.model {
        return Err(mismatch("model", found.model.clone(), want.model.clone()));
    }
    if found.layer != want.layer {
        return Err(mismatch("layer", found.layer.clone(), want.layer.clone()));
    }
    if found.dim != want.dim {
        return Err(mismatch("dim", found.dim.to_string(), want.dim.to_string()));
    }
    if format.projection != want_format.projection {
        return Err(mismatch(
            "projection",
            format.projection_text().to_owned(),
            want_format.projection_text().to_owned(),
        ));
    }
    if format.precision != want_format.precision {
        return Err(mismatch(
            "precision",
            format.precision.to_string(),
            want_format.precision.to_string(),
        ));
    }
    Ok(())
}

/// Parses one record buffer; `None` when its checksum fails.
fn decode_record(buf: &[u8], precision: Precision, values: &mut Vec<f32>) -> Option<(u64, u64)> {
    let (body, crc) = buf.split_at_checked(buf.len().checked_sub(4)?)?;
    if crc32c::crc32c(body) != u32::from_le_bytes(crc.try_into().ok()?) {
        return None;
    }
    let mut c = Cursor(body);
    let seq = c.u64()?;
    let ts = c.u64()?;
    values.clear();
    match precision {
        Precision::F32 => values.extend(
            c.0.chunks_exact(4).filter_map(|b| Some(f32::from_le_bytes(b.try_into().ok()?))),
        ),
        Precision::F16 => values.extend(c.0.chunks_exact(2).filter_map(|b| {
            Some(half::f16::from_bits(u16::from_le_bytes(b.try_into().ok()?)).to_f32())
        })),
    }
    Some((seq, ts))
}

fn encode_record(
    buf: &mut Vec<u8>,
    precision: Precision,
    seq: u64,
    timestamp_ns: u64,
    descriptor: &[f32],
) {
    buf.clear();
    buf.extend_from_slice(&seq.to_le_bytes());
    buf.extend_from_slice(&timestamp_ns.to_le_bytes());
    match precision {
        Precision::F32 => {
            for v in descriptor {
                buf.extend_from_slice(&v.to_le_bytes());
            }
        }
        Precision::F16 => {
            for v in descriptor {
                buf.extend_from_slice(&half::f16::from_f32(*v).to_bits().to_le_bytes());
            }
        }
    }
    let crc = crc32c::crc32c(buf);
    buf.extend_from_slice(&crc.to_le_bytes());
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
    let rlen = record_len_as(header.spec.dim, precision);
    let body = file_len.saturating_sub(header.len as u64);
    if body < rlen as u64 {
        // Not even one whole record: never allocate a record buffer larger than the file
        // (a header's dim is only trusted as far as the file's own size backs it).
        let torn = (body > 0).then_some(TornTail {
            offset: header.len as u64,
            bytes: body,
            saved_to: None,
        });
        let end = header.len as u64;
        return Ok((map, header, end, torn));
    }
    map.reserve(usize::try_from(body / rlen as u64).unwrap_or(0));
    let mut reader = io::BufReader::with_capacity(rlen.clamp(1 << 16, 1 << 22), &mut *file);
    let mut buf = vec![0u8; rlen];
    let mut values = Vec::with_capacity(header.spec.dim);
    let mut offset = header.len as u64;
    let mut index = 0u64;
    // First bad record (offset, index, reason) and whether anything valid follows it.
    let mut first_bad: Option<(u64, u64, String)> = None;
    loop {
        let got = read_full(&mut reader, &mut buf).map_err(io_err(path, "read record"))?;
        if got == 0 {
            break;
        }
        if got < rlen {
            first_bad.get_or_insert((
                offset,
                index,
                format!("incomplete record: {got} of {rlen} bytes"),
            ));
            break;
        }
        match decode_record(&buf, precision, &mut values) {
            None => {
                first_bad.get_or_insert((offset, index, "checksum mismatch".to_owned()));
            }
            Some((seq, ts)) => {
                if let Some((bad_offset, bad_index, reason)) = first_bad {
                    // A valid record after a bad one: corruption in the middle, not a torn tail.
                    return Err(MapFileError::Corrupt {
                        path: path.to_path_buf(),
                        index: bad_index,
                        offset: bad_offset,
                        reason,
                        valid_before: map.len(),
                    });
                }
                map.append(seq, ts, &values).map_err(|e| MapFileError::Corrupt {
                    path: path.to_path_buf(),
                    index,
                    offset,
                    reason: e.to_string(),
                    valid_before: map.len(),
                })?;
            }
        }
        offset += rlen as u64;
        index += 1;
    }
    let good_end = first_bad.as_ref().map_or(offset, |b| b.0);
    let torn = (good_end < file_len).then(|| TornTail {
        offset: good_end,
        bytes: file_len - good_end,
        saved_to: None,
    });
    Ok((map, header, good_end, torn))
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
        version: header.version,
        format: header.format,
        torn_tail,
    };
    Ok((map, report))
}

fn unix_ns_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

fn sync_dir(path: &Path) -> Result<(), MapFileError> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    File::open(dir).and_then(|d| d.sync_all()).map_err(io_err(dir, "fsync directory"))
}

/// Shared state of the interval flusher thread.
struct Flusher {
    stop: Option<mpsc::Sender<()>>,
    thread: Option<JoinHandle<()>>,
    dirty: Arc<std::sync::atomic::AtomicBool>,
    error: Arc<Mutex<Option<String>>>,
}

impl Flusher {
    fn start(file: File, every: Duration) -> Self {
        let (stop, rx) = mpsc::channel::<()>();
        let dirty = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let error = Arc::new(Mutex::new(None));
        let (d, e) = (dirty.clone(), error.clone());
        let thread = std::thread::Builder::new()
            .name("map-flush".into())
            .spawn(move || {
                // Wakes every `every`; any message or a dropped sender means stop.
                while let Err(RecvTimeoutError::Timeout) = rx.recv_timeout(every) {
                    if d.swap(false, std::sync::atomic::Ordering::AcqRel)
                        && let Err(err) = file.sync_data()
                        && let Ok(mut slot) = e.lock()
                    {
                        *slot = Some(err.to_string());
                    }
                }
            })
            .ok();
        Self { stop: Some(stop), thread, dirty, error }
    }
}

impl Drop for Flusher {
    fn drop(&mut self) {
        self.stop.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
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
        if to.exists() {
            return Err(MapFileError::Io {
                path: to.to_path_buf(),
                op: "create",
                source: io::Error::new(io::ErrorKind::AlreadyExists, "the new map file exists"),
            });
        }
        let (mut new, _) = DurableMap::open_with(to, old.spec(), format, FlushPolicy::Never)?;
        for r in old.records() {
            new.insert(r.seq, r.timestamp_ns, r.descriptor).map_err(|e| match e {
                InsertError::File(f) => f,
                InsertError::Rejected(e) => MapFileError::Corrupt {
                    path: from.to_path_buf(),
                    index: new.map().len() as u64,
                    offset: 0,
                    reason: e.to_string(),
                    valid_before: new.map().len(),
                },
            })?;
        }
        new.sync()?;
        Ok(new.map().len())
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
        seq: u64,
        timestamp_ns: u64,
        descriptor: &[f32],
    ) -> Result<(), MapFileError> {
        if let Some(reason) = &self.poisoned {
            return Err(MapFileError::Poisoned { path: self.path.clone(), reason: reason.clone() });
        }
        self.take_flusher_error()?;
        if descriptor.len() != self.spec.dim {
            return Err(MapFileError::Mismatch {
                path: self.path.clone(),
                field: "dim",
                in_file: self.spec.dim.to_string(),
                in_config: descriptor.len().to_string(),
            });
        }
        encode_record(&mut self.buf, self.precision, seq, timestamp_ns, descriptor);
        if let Err(e) = self.file.write_all(&self.buf) {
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
            }
            return Err(MapFileError::Io {
                path: self.path.clone(),
                op: "append record",
                source: e,
            });
        }
        self.end += self.buf.len() as u64;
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
                    f.dirty.store(true, std::sync::atomic::Ordering::Release);
                }
            }
            FlushPolicy::Never => {}
        }
        Ok(())
    }

    /// Forces every appended record to stable storage now (`fdatasync`).
    pub fn sync(&mut self) -> Result<(), MapFileError> {
        self.file.sync_data().map_err(io_err(&self.path, "fsync"))?;
        self.unsynced = 0;
        self.take_flusher_error()
    }

    fn take_flusher_error(&self) -> Result<(), MapFileError> {
        if let Some(f) = &self.flusher
            && let Ok(mut slot) = f.error.lock()
            && let Some(msg) = slot.take()
        {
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

/// Why an insert into a [`DurableMap`] failed. Either way nothing was stored.
#[derive(Debug, thiserror::Error)]
pub enum InsertError {
    /// The record itself is invalid (wrong dim, NaN, duplicate or out-of-order seq).
    #[error(transparent)]
    Rejected(#[from] MapError),
    /// Writing it failed.
    #[error(transparent)]
    File(#[from] MapFileError),
}

/// The map and its file together: what the mapper runs on. An insert is validated, written (and
/// synced as the policy says), and only then added to the in-memory map.
#[derive(Debug)]
pub struct DurableMap {
    map: Map,
    file: MapFile,
    /// Where the approximate index is saved, and how many rows its saved copy covers.
    index_file: PathBuf,
    index_saved: usize,
    index_report: Option<IndexReport>,
}

/// Rows inserted since the index file was saved after which it is saved again (at least; and
/// at least an eighth of the map): what a restart after `kill -9` rebuilds at most.
pub const INDEX_SAVE_EVERY: usize = 20_000;

impl DurableMap {
    /// Opens the map file at `path` for appending, creating it (with its header) when absent,
    /// and loads its records into memory.
    ///
    /// An existing file must have this format's magic and version and a header whose model,
    /// layer and dim equal `spec`; otherwise the error names the file and both values, and the
    /// file is not modified. A torn tail (bytes after the last good record with no valid record
    /// after them) is copied to `<path>.torn-<unix-ns>` and then cut off, and reported in the
    /// [`LoadReport`]; a corrupt record followed by a valid one is an error and the file is left
    /// as it is. The file stays locked (exclusive `flock`) until the `DurableMap` is dropped.
    /// Rules and guarantees: `docs/MAPFILE.md`.
    pub fn open(
        path: impl AsRef<Path>,
        spec: &MapSpec,
        policy: FlushPolicy,
    ) -> Result<(Self, LoadReport), MapFileError> {
        Self::open_with(path, spec, &MapFormat::default(), policy)
    }

    /// [`DurableMap::open`] for a map whose values are stored as `format` says (precision,
    /// projection id); an existing file must have the same format (else `Mismatch`, naming the
    /// field, both values and the file, which is not modified). Searched exactly.
    pub fn open_with(
        path: impl AsRef<Path>,
        spec: &MapSpec,
        format: &MapFormat,
        policy: FlushPolicy,
    ) -> Result<(Self, LoadReport), MapFileError> {
        Self::open_indexed(path, spec, format, policy, IndexOptions::exact())
    }

    /// [`DurableMap::open_with`], the map searched as `index` says. With an approximate index
    /// (now, or once `auto` reaches its size) the graph is reloaded from `<path>.index` when that
    /// file matches the map file (`docs/MAPFILE.md`, The index file) and the records after it
    /// are added; otherwise it is rebuilt from the map file. Either way no place is lost: the
    /// map file is the record, the index file a cache. [`DurableMap::index_report`] says what was
    /// done (and why an index file was refused).
    pub fn open_indexed(
        path: impl AsRef<Path>,
        spec: &MapSpec,
        format: &MapFormat,
        policy: FlushPolicy,
        index: IndexOptions,
    ) -> Result<(Self, LoadReport), MapFileError> {
        let path = path.as_ref();
        let (file, mut map, report) = MapFile::open(path, spec, format, policy)?;
        let index_file = index_path(path);
        map.deferred = false;
        map.index = index;
        let mut dm = Self { map, file, index_file, index_saved: 0, index_report: None };
        if index.kind.approximate_at(dm.map.len(), spec.dim) {
            dm.start_index()?;
        } else {
            dm.map.rebuild_screen();
        }
        Ok((dm, report))
    }

    /// Loads the graph from the index file (or rebuilds it), recording what happened.
    fn start_index(&mut self) -> Result<(), MapFileError> {
        let t0 = std::time::Instant::now();
        let params = self.map.index.params;
        let created = self.file.created_unix_ns();
        let (loaded, refused) = match indexfile::load(&self.map, created, params, &self.index_file)
        {
            Ok(a) => (a, None),
            Err(why) => (None, Some(why)),
        };
        let from = loaded.as_ref().map_or(0, |a| a.len());
        let ann_err = |e: MapError| MapFileError::Io {
            path: self.index_file.clone(),
            op: "build the approximate index",
            source: io::Error::other(e.to_string()),
        };
        self.map.start_ann(loaded).map_err(ann_err)?;
        self.index_saved = from;
        self.index_report = Some(IndexReport {
            path: self.index_file.clone(),
            loaded: from,
            added: self.map.len() - from,
            seconds: t0.elapsed().as_secs_f64(),
            refused,
        });
        Ok(())
    }

    /// [`Map::set_search_params`] on the map (the search effort of the approximate index).
    pub fn set_search_params(&mut self, expansion_search: usize, candidates: usize) {
        self.map.set_search_params(expansion_search, candidates);
    }

    /// What opening found of the approximate index (`None` while the map is searched
    /// exactly).
    pub fn index_report(&self) -> Option<&IndexReport> {
        self.index_report.as_ref()
    }

    /// Writes the approximate index to `<map file>.index` now (nothing when exact). Also done
    /// every [`INDEX_SAVE_EVERY`] inserts (at least an eighth of the map) and on drop.
    pub fn save_index(&mut self) -> Result<(), MapFileError> {
        if !self.map.is_approximate() || self.index_saved == self.map.len() {
            return Ok(());
        }
        indexfile::save(&self.map, self.file.created_unix_ns(), &self.index_file).map_err(
            |reason| MapFileError::Io {
                path: self.index_file.clone(),
                op: "save the approximate index",
                source: io::Error::other(reason),
            },
        )?;
        self.index_saved = self.map.len();
        Ok(())
    }

    /// Validates, persists and adds one record. `Ok` = acknowledged. An approximate index that
    /// fails to take it (the map is then searched exactly) or to be saved is not a failed
    /// insert: the record is in the file.
    pub fn insert(
        &mut self,
        seq: u64,
        timestamp_ns: u64,
        descriptor: &[f32],
    ) -> Result<(), InsertError> {
        self.map.check_append(seq, descriptor)?;
        self.file.append(seq, timestamp_ns, descriptor)?;
        let was_approximate = self.map.is_approximate();
        match self.map.append(seq, timestamp_ns, descriptor) {
            Ok(()) | Err(MapError::Ann(_)) => {}
            Err(e) => return Err(e.into()),
        }
        if self.map.is_approximate() {
            if !was_approximate {
                // `auto` just built the graph over the whole map
                self.index_saved = 0;
            }
            let every = INDEX_SAVE_EVERY.max(self.map.len() / 8);
            if self.map.len() - self.index_saved >= every {
                let _ = self.save_index();
            }
        }
        Ok(())
    }
    /// The in-memory map (for searches).
    pub fn map(&self) -> &Map {
        &self.map
    }
    /// The file.
    pub fn file(&self) -> &MapFile {
        &self.file
    }
    /// Forces every inserted record to stable storage (and saves the approximate index).
    pub fn sync(&mut self) -> Result<(), MapFileError> {
        self.file.sync()?;
        self.save_index()
    }
}

impl Drop for DurableMap {
    fn drop(&mut self) {
        // Clean close: the index file covers the whole map, so the next open only loads it.
        // (A failure leaves an older index file, which the next open extends or rebuilds.)
        let _ = self.save_index();
    }
}
