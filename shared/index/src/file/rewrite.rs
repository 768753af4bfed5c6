//! Whole-file rewrites, each into a new file that must not exist, the old ones never
//! modified: migrating an old version, compacting, merging two maps.

use std::io;
use std::path::Path;

use super::durable::DurableMap;
use super::error::MapFileError;
use super::flush::FlushPolicy;
use super::load::LoadReport;
use super::mapfile::MapFile;
use crate::format::MapFormat;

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

impl MapFile {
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
}
