//! The on-disk descriptor cache: a re-run of `dejavu eval` only matches.
//!
//! One file per (describer, layer, transform, image set), named by the SHA-256 of all of them:
//! the describer's identity (model name, weights, preprocessing), the layer, the synthetic
//! transform (if any) and the SHA-256 of every image file's bytes, in order. Any change to an
//! image, the model or the preprocessing gives a new key, so a stale entry is never read.
//!
//! File layout (little-endian): magic `DJVDESC2`, `u64 rows`, `u64 dim`, `f64 ms_per_image`,
//! then `rows * dim` IEEE half-precision (f16) values, row-major. Half precision halves the disk
//! and I/O of the large early layers (a GoogLeNet conv1 descriptor is 802 816 values); for
//! L2-normalised rows it changes each value by at most 2^-11 relative, far below what moves a
//! nearest neighbour or an AP at the reported precision. Files are written under a temporary name and renamed
//! when complete; a file of the wrong size is treated as absent and rewritten.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;
use sha2::{Digest, Sha256};

use crate::error::{EvalError, Result};
use crate::protocol::DescriptorMatrix;

const MAGIC: &[u8; 8] = b"DJVDESC2";
const HEADER: u64 = 8 + 8 + 8 + 8;
/// Values per parallel f16 <-> f32 conversion task (the conversions use the F16C unit).
const CONVERT_CHUNK: usize = 1 << 16;

/// SHA-256 of each file's bytes, in order.
pub fn hash_files(paths: &[PathBuf]) -> Result<Vec<[u8; 32]>> {
    paths
        .iter()
        .map(|p| {
            let bytes = std::fs::read(p).map_err(|e| EvalError::io(p, e))?;
            Ok(Sha256::digest(&bytes).into())
        })
        .collect()
}

/// The cache key of one layer of one image set.
pub fn key(describer: &str, layer: &str, transform: &str, images: &[[u8; 32]]) -> String {
    let mut h = Sha256::new();
    for part in ["dejavu-eval-cache-v1", describer, layer, transform] {
        h.update((part.len() as u64).to_le_bytes());
        h.update(part.as_bytes());
    }
    h.update((images.len() as u64).to_le_bytes());
    for i in images {
        h.update(i);
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// A cached descriptor set and the extraction time it cost.
#[derive(Clone, Debug, PartialEq)]
pub struct Cached {
    /// One descriptor per image, in image order.
    pub matrix: DescriptorMatrix,
    /// Extraction time per image, in milliseconds, measured when the set was computed.
    pub ms_per_image: f64,
}

/// The on-disk descriptor cache: one file per (describer, layer, transform, image set) key.
#[derive(Clone, Debug)]
pub struct Cache {
    dir: PathBuf,
}

impl Cache {
    /// A cache in folder `dir` (created on the first store).
    pub fn new(dir: impl Into<PathBuf>) -> Cache {
        Cache { dir: dir.into() }
    }

    /// The cache's folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn path(&self, key: &str) -> PathBuf {
        self.dir.join(format!("{key}.desc"))
    }

    /// Whether a complete entry exists (checked by size).
    pub fn contains(&self, key: &str) -> bool {
        read_header(&self.path(key)).is_ok_and(|h| h.is_some())
    }

    /// The entry, or `None` when absent or incomplete.
    pub fn load(&self, key: &str) -> Result<Option<Cached>> {
        let path = self.path(key);
        let Some((rows, dim, ms)) = read_header(&path)? else { return Ok(None) };
        let file = File::open(&path).map_err(|e| EvalError::io(&path, e))?;
        let mut r = BufReader::new(file);
        r.seek(SeekFrom::Start(HEADER)).map_err(|e| EvalError::io(&path, e))?;
        let n = rows * dim;
        let mut bytes = vec![0u8; n * 2];
        r.read_exact(&mut bytes).map_err(|e| EvalError::io(&path, e))?;
        let mut data = vec![0f32; n];
        data.par_chunks_mut(CONVERT_CHUNK).zip(bytes.par_chunks(2 * CONVERT_CHUNK)).for_each(
            |(d, b)| {
                let h: Vec<half::f16> =
                    b.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]])).collect();
                h.convert_to_f32_slice(d);
            },
        );
        let matrix = DescriptorMatrix::from_shape_vec((rows, dim), data)
            .expect("rows × dim values were read");
        Ok(Some(Cached { matrix, ms_per_image: ms }))
    }

    /// Starts writing an entry of `dim`-dimensional rows.
    pub fn writer(&self, key: &str, dim: usize) -> Result<CacheWriter> {
        std::fs::create_dir_all(&self.dir).map_err(|e| EvalError::io(&self.dir, e))?;
        let tmp = tempfile::Builder::new()
            .prefix(".partial-")
            .tempfile_in(&self.dir)
            .map_err(|e| EvalError::io(&self.dir, e))?;
        let mut w =
            CacheWriter { tmp: Some(BufWriter::new(tmp)), dest: self.path(key), dim, rows: 0 };
        w.write_header(0, 0.0)?;
        Ok(w)
    }
}

/// Returns (rows, dim, ms_per_image) of a complete entry, `None` when absent or wrong size.
fn read_header(path: &Path) -> Result<Option<(usize, usize, f64)>> {
    let Ok(mut f) = File::open(path) else { return Ok(None) };
    let len = f.metadata().map_err(|e| EvalError::io(path, e))?.len();
    let mut h = [0u8; HEADER as usize];
    if f.read_exact(&mut h).is_err() || &h[..8] != MAGIC {
        return Ok(None);
    }
    let u = |i: usize| u64::from_le_bytes(h[i..i + 8].try_into().unwrap_or([0; 8]));
    let (rows, dim) = (u(8), u(16));
    let ms = f64::from_le_bytes(h[24..32].try_into().unwrap_or([0; 8]));
    if dim == 0
        || rows.checked_mul(dim).and_then(|n| n.checked_mul(2)).and_then(|n| n.checked_add(HEADER))
            != Some(len)
    {
        return Ok(None);
    }
    Ok(Some((rows as usize, dim as usize, ms)))
}

/// Streams rows into a cache entry; [`CacheWriter::finish`] makes it visible.
pub struct CacheWriter {
    tmp: Option<BufWriter<tempfile::NamedTempFile>>,
    dest: PathBuf,
    dim: usize,
    rows: usize,
}

impl CacheWriter {
    fn io(&self, e: std::io::Error) -> EvalError {
        EvalError::Cache { path: self.dest.clone(), message: e.to_string() }
    }

    fn write_header(&mut self, rows: usize, ms: f64) -> Result<()> {
        let dim = self.dim as u64;
        let Some(w) = self.tmp.as_mut() else { return Ok(()) };
        let mut h = Vec::with_capacity(HEADER as usize);
        h.extend_from_slice(MAGIC);
        h.extend_from_slice(&(rows as u64).to_le_bytes());
        h.extend_from_slice(&dim.to_le_bytes());
        h.extend_from_slice(&ms.to_le_bytes());
        let r = w
            .seek(SeekFrom::Start(0))
            .and_then(|_| w.write_all(&h))
            .and_then(|_| w.seek(SeekFrom::End(0)).map(|_| ()));
        r.map_err(|e| self.io(e))
    }

    /// Appends rows (a multiple of `dim` values).
    pub fn append(&mut self, rows: &[f32]) -> Result<()> {
        if !rows.len().is_multiple_of(self.dim) {
            return Err(EvalError::Cache {
                path: self.dest.clone(),
                message: format!(
                    "{} values is not a whole number of {}-d rows",
                    rows.len(),
                    self.dim
                ),
            });
        }
        let mut bytes = vec![0u8; rows.len() * 2];
        bytes.par_chunks_mut(2 * CONVERT_CHUNK).zip(rows.par_chunks(CONVERT_CHUNK)).for_each(
            |(b, r)| {
                let mut h = vec![half::f16::ZERO; r.len()];
                h.convert_from_f32_slice(r);
                for (d, v) in b.chunks_exact_mut(2).zip(&h) {
                    d.copy_from_slice(&v.to_le_bytes());
                }
            },
        );
        let Some(w) = self.tmp.as_mut() else { return Ok(()) };
        let r = w.write_all(&bytes);
        r.map_err(|e| self.io(e))?;
        self.rows += rows.len() / self.dim;
        Ok(())
    }

    /// Writes the header and renames the entry into place.
    pub fn finish(mut self, ms_per_image: f64) -> Result<()> {
        self.write_header(self.rows, ms_per_image)?;
        let Some(w) = self.tmp.take() else { return Ok(()) };
        let tmp = w
            .into_inner()
            .map_err(|e| EvalError::Cache { path: self.dest.clone(), message: e.to_string() })?;
        tmp.persist(&self.dest)
            .map_err(|e| EvalError::Cache { path: self.dest.clone(), message: e.to_string() })?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_partial_entries() {
        let dir = tempfile::tempdir().expect("tempdir");
        let cache = Cache::new(dir.path().join("c"));
        let k = key("squeezenet|w|pre", "pool5", "", &[[1; 32], [2; 32]]);
        assert_ne!(k, key("squeezenet|w|pre", "pool5", "", &[[1; 32], [3; 32]]));
        assert_ne!(k, key("squeezenet|w|pre", "pool3", "", &[[1; 32], [2; 32]]));
        assert!(cache.load(&k).expect("load").is_none());
        let mut w = cache.writer(&k, 3).expect("writer");
        w.append(&[1.0, 2.0, 0.333_333]).expect("row");
        w.append(&[4.0, 5.0, 6.0, 7.0, 8.0, 9.0]).expect("rows");
        assert!(w.append(&[1.0]).is_err());
        assert!(!cache.contains(&k), "not visible before finish");
        w.finish(12.5).expect("finish");
        let got = cache.load(&k).expect("load").expect("present");
        assert_eq!(got.matrix.dim(), (3, 3));
        assert_eq!(got.matrix[[2, 2]], 9.0);
        assert!((got.matrix[[0, 2]] - 0.333_333).abs() < 0.333_333 / 2048.0, "f16 rounding");
        assert_eq!(got.ms_per_image, 12.5);
        // A truncated file is a miss, not an error.
        let p = cache.path(&k);
        let bytes = std::fs::read(&p).expect("read");
        std::fs::write(&p, &bytes[..bytes.len() - 2]).expect("truncate");
        assert!(cache.load(&k).expect("load").is_none());
        // An abandoned writer leaves no entry.
        drop(cache.writer(&k, 3).expect("writer"));
        assert!(cache.load(&k).expect("load").is_none());
    }
}
