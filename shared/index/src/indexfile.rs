//! The approximate index saved beside the map file, so that a restart reloads it instead of
//! rebuilding it: `<map>.index` (the graph, usearch's own format) and `<map>.index.meta` (what
//! it covers and its checksum). The map file stays the only record of what was acknowledged:
//! the index file is a cache of it, checked against it on load and rebuilt from it when it does
//! not match (`docs/MAPFILE.md`, The index file).
//!
//! Meta layout (little-endian): magic `DJVUIDX\0`, u32 version = 3, u64 the map file's
//! creation stamp, u32 dim, u32 the graph's values per vector (the leading `dim'` ≤ dim), u32
//! quantisation (1 = f32, 2 = f16, 3 = 8-bit codes), f32 the codes' scale (0 for floats), u32
//! connectivity, u32 expansion_add, u64 rows covered `n`, u64 seq of row `n − 1`, u64 index
//! file length, u32 CRC-32C of the index file, u32 CRC-32C of everything before it. A meta of
//! another version is refused (the graph is rebuilt).

use std::fs::{File, OpenOptions};
use std::io::{self, Read, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

use crate::ann::{Ann, AnnParams, GraphPrecision};
use crate::map::Map;

const MAGIC: [u8; 8] = *b"DJVUIDX\0";
const VERSION: u32 = 3;
const META_LEN: usize = 8 + 4 + 8 + 4 + 4 + 4 + 4 + 4 + 4 + 8 + 8 + 8 + 4 + 4;

/// What loading (or rebuilding) the approximate index found and cost.
#[derive(Debug, Clone, PartialEq)]
pub struct IndexReport {
    /// The index file.
    pub path: PathBuf,
    /// Rows taken from the index file (0 when it was absent or refused).
    pub loaded: usize,
    /// Rows added from the map file (the whole map when rebuilt).
    pub added: usize,
    /// Wall time of loading and adding, seconds.
    pub seconds: f64,
    /// Why the index file was not used, when it existed: it is rebuilt from the map file and
    /// no place is lost.
    pub refused: Option<String>,
}

impl std::fmt::Display for IndexReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if let Some(why) = &self.refused {
            write!(f, "index file {}: {why}; rebuilt from the map file: ", self.path.display())?;
        } else {
            write!(f, "index file {}: ", self.path.display())?;
        }
        write!(f, "{} places loaded, {} added, in {:.2} s", self.loaded, self.added, self.seconds)
    }
}

/// The index file of the map file `map_path`.
pub fn index_path(map_path: &Path) -> PathBuf {
    let mut s = map_path.as_os_str().to_owned();
    s.push(".index");
    PathBuf::from(s)
}

fn meta_path(index: &Path) -> PathBuf {
    let mut s = index.as_os_str().to_owned();
    s.push(".meta");
    PathBuf::from(s)
}

fn tmp_path(p: &Path) -> PathBuf {
    let mut s = p.as_os_str().to_owned();
    s.push(format!(".tmp-{}", std::process::id()));
    PathBuf::from(s)
}

struct Meta {
    created: u64,
    dim: u32,
    graph_dim: u32,
    quantization: u32,
    scale: f32,
    connectivity: u32,
    expansion_add: u32,
    rows: u64,
    last_seq: u64,
    file_len: u64,
    file_crc: u32,
}

impl Meta {
    fn encode(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(META_LEN);
        b.extend_from_slice(&MAGIC);
        b.extend_from_slice(&VERSION.to_le_bytes());
        b.extend_from_slice(&self.created.to_le_bytes());
        b.extend_from_slice(&self.dim.to_le_bytes());
        b.extend_from_slice(&self.graph_dim.to_le_bytes());
        b.extend_from_slice(&self.quantization.to_le_bytes());
        b.extend_from_slice(&self.scale.to_le_bytes());
        b.extend_from_slice(&self.connectivity.to_le_bytes());
        b.extend_from_slice(&self.expansion_add.to_le_bytes());
        b.extend_from_slice(&self.rows.to_le_bytes());
        b.extend_from_slice(&self.last_seq.to_le_bytes());
        b.extend_from_slice(&self.file_len.to_le_bytes());
        b.extend_from_slice(&self.file_crc.to_le_bytes());
        let crc = crc32c::crc32c(&b);
        b.extend_from_slice(&crc.to_le_bytes());
        b
    }

    fn decode(b: &[u8]) -> Result<Self, String> {
        // the version first: a meta of another version has another length too
        let version = b.get(8..12).map(|v| u32::from_le_bytes(v.try_into().unwrap_or_default()));
        if b.starts_with(&MAGIC)
            && let Some(v) = version.filter(|&v| v != VERSION)
        {
            return Err(format!("meta version {v}, this build reads {VERSION}"));
        }
        if b.len() != META_LEN {
            return Err(format!("meta file is {} bytes, not {META_LEN}", b.len()));
        }
        let (body, crc) = b.split_at(META_LEN - 4);
        let stored = u32::from_le_bytes(crc.try_into().unwrap_or_default());
        if stored != crc32c::crc32c(body) {
            return Err("meta file checksum does not match its content".into());
        }
        if body.get(..8) != Some(&MAGIC[..]) {
            return Err("meta file does not start with DJVUIDX".into());
        }
        let mut at = 8;
        let mut u = |n: usize| -> u64 {
            let v = body.get(at..at + n).unwrap_or_default();
            at += n;
            let mut buf = [0u8; 8];
            buf.get_mut(..v.len()).unwrap_or_default().copy_from_slice(v);
            u64::from_le_bytes(buf)
        };
        let version = u(4) as u32;
        if version != VERSION {
            return Err(format!("meta version {version}, this build reads {VERSION}"));
        }
        Ok(Self {
            created: u(8),
            dim: u(4) as u32,
            graph_dim: u(4) as u32,
            quantization: u(4) as u32,
            scale: f32::from_bits(u(4) as u32),
            connectivity: u(4) as u32,
            expansion_add: u(4) as u32,
            rows: u(8),
            last_seq: u(8),
            file_len: u(8),
            file_crc: u(4) as u32,
        })
    }
}

fn file_crc(path: &Path) -> io::Result<(u64, u32)> {
    let mut f = File::open(path)?;
    let mut buf = vec![0u8; 1 << 20];
    let (mut len, mut crc) = (0u64, 0u32);
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        crc = crc32c::crc32c_append(crc, buf.get(..n).unwrap_or_default());
        len += n as u64;
    }
    Ok((len, crc))
}

fn path_str(p: &Path) -> Result<&str, String> {
    p.to_str().ok_or_else(|| format!("path {} is not UTF-8", p.display()))
}

/// Writes the map's graph to `index` and its meta beside it, each to a temporary file synced
/// and renamed over the old one (a crash leaves the old pair, the new pair, or a pair whose
/// checksum fails and is rebuilt). `created` is the map file's creation stamp.
pub(crate) fn save(map: &Map, created: u64, index: &Path) -> Result<(), String> {
    let Some(ann) = map.ann() else { return Ok(()) };
    let rows = ann.len();
    let last_seq = match rows.checked_sub(1).and_then(|i| map.record_at(i)) {
        Some(r) => r.seq,
        None => return Ok(()),
    };
    let tmp = tmp_path(index);
    let meta = meta_path(index);
    let meta_tmp = tmp_path(&meta);
    let result = (|| -> Result<(), String> {
        ann.save(path_str(&tmp)?).map_err(|e| e.to_string())?;
        let (file_len, crc) = file_crc(&tmp).map_err(|e| format!("read back: {e}"))?;
        File::open(&tmp).and_then(|f| f.sync_all()).map_err(|e| format!("fsync: {e}"))?;
        let m = Meta {
            created,
            dim: map.dim() as u32,
            graph_dim: ann.dim() as u32,
            quantization: ann.params().quantization.code(),
            scale: ann.scale(),
            connectivity: ann.params().connectivity as u32,
            expansion_add: ann.params().expansion_add as u32,
            rows: rows as u64,
            last_seq,
            file_len,
            file_crc: crc,
        };
        let mut f = OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(&meta_tmp)
            .map_err(|e| format!("create {}: {e}", meta_tmp.display()))?;
        f.write_all(&m.encode())
            .and_then(|()| f.sync_all())
            .map_err(|e| format!("write meta: {e}"))?;
        // meta first: an index newer than its meta fails the checksum and is rebuilt
        let _ = std::fs::remove_file(&meta);
        std::fs::rename(&tmp, index).map_err(|e| format!("rename: {e}"))?;
        std::fs::rename(&meta_tmp, &meta).map_err(|e| format!("rename meta: {e}"))?;
        if let Some(dir) = index.parent().filter(|d| !d.as_os_str().is_empty()) {
            let _ = File::open(dir).and_then(|d| d.sync_all());
        }
        Ok(())
    })();
    let _ = std::fs::remove_file(&tmp);
    let _ = std::fs::remove_file(&meta_tmp);
    result.map_err(|e| format!("index file {}: saving: {e}", index.display()))
}

/// What the index file beside a map file holds, from its meta (the graph is not loaded):
/// `dejavu map info`'s line on it.
#[derive(Debug, Clone, PartialEq)]
pub enum IndexFileState {
    /// No index file: a mapper searching the map approximately builds the graph when it opens it.
    Absent,
    /// An index file whose meta and checksum match this map file.
    Saved(IndexFileInfo),
    /// An index file a mapper refuses, and why (it rebuilds the graph from the map file).
    Refused(String),
}

/// A saved graph's parameters and extent (docs/MAPFILE.md, The index file).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IndexFileInfo {
    /// Places it covers: the map's first `places` rows (those inserted since are added on open).
    pub places: u64,
    /// Values per descriptor.
    pub dim: u32,
    /// Values per vector of the graph (the descriptors' first `graph_dim`).
    pub graph_dim: u32,
    /// The graph's vectors' precision (`None`: a code this build does not know).
    pub precision: Option<GraphPrecision>,
    /// The 8-bit codes' scale (0 for floats).
    pub scale: f32,
    /// HNSW `M`.
    pub connectivity: u32,
    /// HNSW `efConstruction`.
    pub expansion_add: u32,
    /// The index file's length in bytes.
    pub bytes: u64,
}

/// The state of the index file `index` beside the map `map` (created at `created`): whether a
/// mapper would use it, and what it holds. The graph's parameters are shown, not compared with
/// any configuration's.
pub fn index_file_state(map: &Map, created: u64, index: &Path) -> IndexFileState {
    match checked_meta(map, created, index) {
        Ok(None) => IndexFileState::Absent,
        Ok(Some(m)) => IndexFileState::Saved(IndexFileInfo {
            places: m.rows,
            dim: m.dim,
            graph_dim: m.graph_dim,
            precision: GraphPrecision::from_code(m.quantization),
            scale: m.scale,
            connectivity: m.connectivity,
            expansion_add: m.expansion_add,
            bytes: m.file_len,
        }),
        Err(why) => IndexFileState::Refused(why),
    }
}

/// The meta of the index file for this map, checked against the map file (its creation stamp,
/// its rows and the seq of the last one covered) and against the index file (length and
/// checksum): `Ok(None)` when there is no index file, `Err(why)` when it does not match.
fn checked_meta(map: &Map, created: u64, index: &Path) -> Result<Option<Meta>, String> {
    let meta = meta_path(index);
    let bytes = match std::fs::read(&meta) {
        Ok(b) => b,
        Err(e) if e.kind() == io::ErrorKind::NotFound => {
            return if index.exists() {
                Err(format!("{} is missing", meta.display()))
            } else {
                Ok(None)
            };
        }
        Err(e) => return Err(format!("reading {}: {e}", meta.display())),
    };
    let m = Meta::decode(&bytes)?;
    if m.created != created {
        return Err("it was saved for another map file (creation stamps differ)".into());
    }
    let rows = usize::try_from(m.rows).unwrap_or(usize::MAX);
    if rows > map.len() {
        return Err(format!("it covers {rows} places, the map file holds {}", map.len()));
    }
    let last = rows.checked_sub(1).and_then(|i| map.record_at(i));
    if last.map(|r| r.seq) != Some(m.last_seq) {
        return Err(format!(
            "its place {} is seq {}, not the map's",
            rows.saturating_sub(1),
            m.last_seq
        ));
    }
    let (len, crc) = file_crc(index).map_err(|e| format!("reading: {e}"))?;
    if len != m.file_len || crc != m.file_crc {
        return Err(format!(
            "checksum mismatch ({len} bytes, CRC {crc:08x}; the meta says {} bytes, {:08x})",
            m.file_len, m.file_crc
        ));
    }
    Ok(Some(m))
}

/// Reads the graph saved for this map: `Ok(None)` when there is no index file, `Err(why)`
/// when there is one that does not match the map (another map file, other parameters, more rows
/// than the map holds, a checksum or content mismatch). The graph covers rows `0..n` of the map,
/// `n <= map.len()`.
pub(crate) fn load(
    map: &Map,
    created: u64,
    params: AnnParams,
    index: &Path,
) -> Result<Option<Ann>, String> {
    let Some(m) = checked_meta(map, created, index)? else { return Ok(None) };
    let q = GraphPrecision::from_code(m.quantization);
    if m.dim as usize != map.dim()
        || m.graph_dim as usize != params.graph_dim(map.dim())
        || q != Some(params.quantization)
        || m.connectivity as usize != params.connectivity
        || m.expansion_add as usize != params.expansion_add
    {
        return Err(format!(
            "it holds {}-d vectors of {}-d places (connectivity {}, expansion_add {}, quantisation code {}), the configuration asks for {}-d of {}-d ({}, {}, {})",
            m.graph_dim,
            m.dim,
            m.connectivity,
            m.expansion_add,
            m.quantization,
            params.graph_dim(map.dim()),
            map.dim(),
            params.connectivity,
            params.expansion_add,
            params.quantization.code()
        ));
    }
    let rows = usize::try_from(m.rows).unwrap_or(usize::MAX);
    let last = rows.checked_sub(1).and_then(|i| map.record_at(i));
    if q == Some(GraphPrecision::I8) && !(m.scale.is_finite() && m.scale > 0.0) {
        return Err(format!("its 8-bit codes' scale is {}, not a positive number", m.scale));
    }
    let ann = Ann::load(path_str(index)?, map.dim(), params, m.scale).map_err(|e| e.to_string())?;
    if ann.len() != rows {
        return Err(format!("it holds {} vectors, its meta says {rows}", ann.len()));
    }
    // the last covered vector is the map's (at the graph's precision)
    if let Some(r) = last
        && ann.holds(rows - 1, r.descriptor) == Some(false)
    {
        return Err(format!("its vector of place {} is not the map's", rows - 1));
    }
    Ok(Some(ann))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta() -> Meta {
        Meta {
            created: 7,
            dim: 256,
            graph_dim: 128,
            quantization: GraphPrecision::I8.code(),
            scale: 150.25,
            connectivity: 16,
            expansion_add: 128,
            rows: 1000,
            last_seq: 999,
            file_len: 4096,
            file_crc: 0xdead_beef,
        }
    }

    #[test]
    fn a_meta_round_trips_and_one_of_another_version_or_damaged_is_refused_saying_so() {
        let bytes = meta().encode();
        assert_eq!(bytes.len(), META_LEN);
        let m = Meta::decode(&bytes).expect("decodes");
        assert_eq!((m.graph_dim, m.scale, m.rows, m.quantization), (128, 150.25, 1000, 3));
        // a version 2 meta (no graph_dim, 4 bytes shorter)
        let mut v2 = bytes[..META_LEN - 4].to_vec();
        v2[8..12].copy_from_slice(&2u32.to_le_bytes());
        let e = Meta::decode(&v2).err().expect("refused");
        assert_eq!(e, "meta version 2, this build reads 3");
        let mut bad = bytes.clone();
        bad[30] ^= 1;
        assert!(Meta::decode(&bad).err().expect("refused").contains("checksum"));
        assert!(Meta::decode(&bytes[..20]).err().expect("refused").contains("bytes, not"));
    }
}
