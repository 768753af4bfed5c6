//! The byte layout of a map file (`docs/MAPFILE.md`, Layout): the checksummed header and the
//! checksummed entries (place records, session entries, link entries), encoded and decoded.
//! Nothing here opens, locks or syncs a file.

use std::io::{self, Read};
use std::path::Path;

use super::error::{MapFileError, io_err};
use crate::format::{MapFormat, Precision};
use crate::link::Link;
use crate::map::MapSpec;
use crate::session::{MAX_SESSION_NAME, Session};

/// First 8 bytes of every map file.
pub const MAGIC: [u8; 8] = *b"DJVUMAP\0";
/// The format version this code writes (and the only one it opens for writing): sessions and
/// the sequence matcher's place links (`DJLK` entries).
pub const FORMAT_VERSION: u32 = 4;
/// The version before links: tagged place records and session entries, no link entries. Read
/// by [`MapFile::load`](crate::MapFile::load) (a map without links) and migrated by
/// `dejavu map compact`, refused by [`DurableMap::open`](crate::DurableMap::open) (a build
/// that reads version 3 only would take a link entry for a torn tail and cut it).
pub const FORMAT_VERSION_3: u32 = 3;
/// The version before sessions: read by [`MapFile::load`](crate::MapFile::load) (its
/// records as one session, [`UNNAMED_SESSION`](crate::UNNAMED_SESSION)) and
/// [`MapFile::migrate`](crate::MapFile::migrate), refused by
/// [`DurableMap::open`](crate::DurableMap::open).
pub const FORMAT_VERSION_2: u32 = 2;
/// The first version (f32 records, no precision or projection in the header, no sessions): read by
/// [`MapFile::load`](crate::MapFile::load) and
/// [`MapFile::migrate`](crate::MapFile::migrate), refused by
/// [`DurableMap::open`](crate::DurableMap::open).
pub const FORMAT_VERSION_1: u32 = 1;
/// Fixed part of the header: magic, version, header length, dim, record length, created.
const FIXED_HEADER: usize = 8 + 4 + 4 + 4 + 4 + 8;
/// Longest header accepted (precision, then model, layer and projection names of at most
/// u16::MAX bytes each).
const MAX_HEADER: usize = FIXED_HEADER + 4 + 3 * (2 + u16::MAX as usize) + 4;

/// First 4 bytes of a place record (version 3): `DJPL`.
pub(super) const PLACE_TAG: [u8; 4] = *b"DJPL";
/// First 4 bytes of a session entry (version 3): `DJSS`.
pub(super) const SESSION_TAG: [u8; 4] = *b"DJSS";
/// First 4 bytes of a link entry (version 4): `DJLK`.
pub(super) const LINK_TAG: [u8; 4] = *b"DJLK";
/// Bytes of a link entry: tag, seq, the seq it links to, CRC-32C.
pub(super) const LINK_LEN: usize = 4 + 8 + 8 + 4;
/// The shortest entry of any kind (a link entry).
pub(super) const MIN_ENTRY: usize = LINK_LEN;
/// Bytes of a session entry before its name: tag, id, start, first seq, name length.
const SESSION_FIXED: usize = 4 + 4 + 8 + 8 + 2;
/// Longest session entry.
pub(super) const MAX_SESSION_ENTRY: usize = SESSION_FIXED + MAX_SESSION_NAME + 4;

/// Bytes of one record of `dim` f32 values in the current version: tag, session, seq,
/// timestamp, values, CRC-32C.
pub fn record_len(dim: usize) -> usize {
    record_len_as(dim, Precision::F32)
}

/// Bytes of one record of `dim` values stored at `precision`, in the current version.
pub fn record_len_as(dim: usize, precision: Precision) -> usize {
    4 + 4 + 8 + 8 + precision.bytes() * dim + 4
}

/// Bytes of one record of a file of format `version` (1 and 2 have no tag and no session).
pub(super) fn record_len_in(version: u32, dim: usize, precision: Precision) -> usize {
    if version >= FORMAT_VERSION_3 {
        record_len_as(dim, precision)
    } else {
        8 + 8 + precision.bytes() * dim + 4
    }
}

/// A decoded header.
pub(super) struct Header {
    /// Model, layer and dim of the descriptors.
    pub(super) spec: MapSpec,
    /// Precision and projection id of the stored values.
    pub(super) format: MapFormat,
    /// The file's format version.
    pub(super) version: u32,
    /// Creation time (ns since the Unix epoch).
    pub(super) created_unix_ns: u64,
    /// Header length in bytes: where the first record starts.
    pub(super) len: usize,
}

/// The header of a new file of `spec` and `format` created at `created_unix_ns`; `path` names
/// it in errors.
pub(super) fn encode_header(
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
pub(super) fn read_full(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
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

/// Reads and checks the header at the start of `file`; `path` names it in errors.
pub(super) fn read_header(file: &mut impl Read, path: &Path) -> Result<Header, MapFileError> {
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
    if !(FORMAT_VERSION_1..=FORMAT_VERSION).contains(&version) {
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
    if dim == 0 || rec != record_len_in(version, dim, precision) {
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

/// Checks that a file's header is the current version and describes the descriptors that
/// `want` and `want_format` ask for; the error names the field and both values.
pub(super) fn check_spec(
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

/// Parses one record buffer of a file of format `version`; `None` when its tag or checksum is
/// wrong. Returns its session (0 before version 3), seq and time stamp.
pub(super) fn decode_record(
    buf: &[u8],
    version: u32,
    precision: Precision,
    values: &mut Vec<f32>,
) -> Option<(u32, u64, u64)> {
    let (body, crc) = buf.split_at_checked(buf.len().checked_sub(4)?)?;
    if crc32c::crc32c(body) != u32::from_le_bytes(crc.try_into().ok()?) {
        return None;
    }
    let mut c = Cursor(body);
    let mut session = 0;
    if version >= FORMAT_VERSION_3 {
        if c.take(4)? != PLACE_TAG {
            return None;
        }
        session = c.u32()?;
    }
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
    Some((session, seq, ts))
}

/// The length of the session entry at the start of `buf` (which holds at least its fixed
/// part), from its name length; `None` when the name is longer than allowed.
pub(super) fn session_entry_len(buf: &[u8]) -> Option<usize> {
    let l = u16::from_le_bytes(buf.get(SESSION_FIXED - 2..SESSION_FIXED)?.try_into().ok()?);
    let l = l as usize;
    (l <= MAX_SESSION_NAME).then_some(SESSION_FIXED + l + 4)
}

/// Bytes of a session entry's fixed part (what [`session_entry_len`] needs).
pub(super) const SESSION_HEAD: usize = SESSION_FIXED;

/// Parses one whole session entry; `None` when its tag, length, checksum or name is wrong.
/// The name's rules are checked by the map it joins.
pub(super) fn decode_session(buf: &[u8]) -> Option<Session> {
    if buf.len() != session_entry_len(buf)? {
        return None;
    }
    let (body, crc) = buf.split_at_checked(buf.len() - 4)?;
    if crc32c::crc32c(body) != u32::from_le_bytes(crc.try_into().ok()?) {
        return None;
    }
    let mut c = Cursor(body);
    if c.take(4)? != SESSION_TAG {
        return None;
    }
    let id = c.u32()?;
    let start_unix_ns = c.u64()?;
    let seq_base = c.u64()?;
    let l = c.u16()? as usize;
    let name = String::from_utf8(c.take(l)?.to_vec()).ok()?;
    Some(Session { id, name, start_unix_ns, seq_base })
}

/// Encodes one session entry (a name of at most [`MAX_SESSION_NAME`] bytes, checked before).
pub(super) fn encode_session(s: &Session) -> Vec<u8> {
    let name = s.name.as_bytes().get(..s.name.len().min(MAX_SESSION_NAME)).unwrap_or_default();
    let mut b = Vec::with_capacity(SESSION_FIXED + name.len() + 4);
    b.extend_from_slice(&SESSION_TAG);
    b.extend_from_slice(&s.id.to_le_bytes());
    b.extend_from_slice(&s.start_unix_ns.to_le_bytes());
    b.extend_from_slice(&s.seq_base.to_le_bytes());
    b.extend_from_slice(&(name.len() as u16).to_le_bytes());
    b.extend_from_slice(name);
    let crc = crc32c::crc32c(&b);
    b.extend_from_slice(&crc.to_le_bytes());
    b
}

/// Parses one link entry ([`LINK_LEN`] bytes); `None` when its tag or checksum is wrong. Its
/// rules (both places stored, order) are checked by the map it joins.
pub(super) fn decode_link(buf: &[u8]) -> Option<Link> {
    let (body, crc) = buf.get(..LINK_LEN)?.split_at_checked(LINK_LEN - 4)?;
    if crc32c::crc32c(body) != u32::from_le_bytes(crc.try_into().ok()?) {
        return None;
    }
    let mut c = Cursor(body);
    if c.take(4)? != LINK_TAG {
        return None;
    }
    Some(Link { seq: c.u64()?, to: c.u64()? })
}

/// Appends the link entries of `links` to `buf`.
pub(super) fn encode_links(buf: &mut Vec<u8>, links: &[Link]) {
    buf.reserve(links.len() * LINK_LEN);
    for l in links {
        let at = buf.len();
        buf.extend_from_slice(&LINK_TAG);
        buf.extend_from_slice(&l.seq.to_le_bytes());
        buf.extend_from_slice(&l.to.to_le_bytes());
        let crc = crc32c::crc32c(buf.get(at..).unwrap_or_default());
        buf.extend_from_slice(&crc.to_le_bytes());
    }
}

/// Whether a valid entry (a place record of `rlen` bytes, a session entry or, from version 4
/// on, a link entry; tag and checksum right) of a file of format `version` starts at
/// `buf[at..]`.
pub(super) fn valid_entry_at(buf: &[u8], at: usize, rlen: usize, version: u32) -> bool {
    let Some(rest) = buf.get(at..) else { return false };
    match rest.get(..4) {
        Some(t) if t == LINK_TAG && version >= FORMAT_VERSION => decode_link(rest).is_some(),
        Some(t) if t == PLACE_TAG => rest.get(..rlen).is_some_and(|r| {
            let (body, crc) = r.split_at(rlen - 4);
            crc.try_into().is_ok_and(|c| crc32c::crc32c(body) == u32::from_le_bytes(c))
        }),
        Some(t) if t == SESSION_TAG => session_entry_len(rest)
            .and_then(|l| rest.get(..l))
            .is_some_and(|e| decode_session(e).is_some()),
        _ => false,
    }
}

/// Encodes one record of the current version into `buf` (cleared first).
pub(super) fn encode_record(
    buf: &mut Vec<u8>,
    precision: Precision,
    session: u32,
    seq: u64,
    timestamp_ns: u64,
    descriptor: &[f32],
) {
    buf.clear();
    buf.extend_from_slice(&PLACE_TAG);
    buf.extend_from_slice(&session.to_le_bytes());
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
