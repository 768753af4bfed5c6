//! The map and its file together ([`DurableMap`]): inserts validated, persisted, then added;
//! the approximate index loaded, rebuilt and saved beside the file.

use std::io;
use std::path::{Path, PathBuf};

use super::error::MapFileError;
use super::flush::FlushPolicy;
use super::load::LoadReport;
use super::mapfile::{MapFile, unix_ns_now};
use crate::ann::IndexOptions;
use crate::format::MapFormat;
use crate::indexfile::{self, IndexReport, index_path};
use crate::link::Link;
use crate::map::{Map, MapError, MapSpec};
use crate::session::{Session, UNNAMED_SESSION};

/// Why an insert into a [`DurableMap`] failed. Either way nothing was stored.
#[derive(Debug, thiserror::Error)]
pub enum InsertError {
    /// The record (or session, or link) itself is invalid (wrong dim, NaN, duplicate or
    /// out-of-order seq, a link to a place not stored).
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
        // the file covers what the graph holds: give it every row first (a failure leaves the
        // map exact, with nothing to save)
        let _ = self.map.index_appended();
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

    /// Starts a new session named `name` (validated; unique in the map) at `start_unix_ns`:
    /// its entry is written and synced, and the records inserted from now on belong to it, its
    /// frame 0 stored as the seq after the map's last ([`Map::start_session`]).
    pub fn start_session(
        &mut self,
        name: &str,
        start_unix_ns: u64,
    ) -> Result<Session, InsertError> {
        let seq_base = self.map.seq_range().map_or(0, |(_, l)| l.saturating_add(1));
        self.push_session(Session {
            id: self.map.sessions().len() as u32,
            name: name.to_owned(),
            start_unix_ns,
            seq_base,
        })
    }

    /// Writes and adds a session checked by [`Map::check_session`].
    fn push_session(&mut self, s: Session) -> Result<Session, InsertError> {
        self.map.check_session(&s)?;
        self.file.append_session(&s)?;
        self.map.push_session(s.clone())?;
        Ok(s)
    }

    /// Validates, persists and adds links between stored places ([`Map::check_links`]): all
    /// of them with one `write(2)`, then the flush policy (`every_record`: synced before this
    /// returns). `Ok` = the links are in the file, as durable as a record acknowledged at the
    /// same moment. An invalid link refuses the whole batch, and nothing is written.
    pub fn add_links(&mut self, links: &[Link]) -> Result<(), InsertError> {
        self.map.check_links(links)?;
        self.file.append_links(links)?;
        self.map.add_links(links)?;
        Ok(())
    }

    /// Copies the sessions of `old` (read from `from`, named in errors) that `keep` accepts,
    /// with their records, seqs shifted up by `shift`, after this map's, and then the links of
    /// `old` between two places it copied: what compacting, merging and migrating write. A
    /// name this map has already gets the suffix `-2`, `-3`, ... Returns the renamed sessions
    /// (old, new).
    pub(crate) fn copy_from(
        &mut self,
        old: &Map,
        from: &Path,
        keep: impl Fn(&Session) -> bool,
        shift: u64,
    ) -> Result<Vec<(String, String)>, MapFileError> {
        let rejected = |e: InsertError, index: usize| match e {
            InsertError::File(f) => f,
            InsertError::Rejected(e) => MapFileError::Corrupt {
                path: from.to_path_buf(),
                index: index as u64,
                offset: 0,
                reason: e.to_string(),
                valid_before: index,
            },
        };
        let mut renamed = Vec::new();
        for s in old.sessions().iter().filter(|s| keep(s)) {
            let mut name = s.name.clone();
            let mut n = 2;
            while self.map.sessions().iter().any(|o| o.name == name) {
                let suffix = format!("-{n}");
                let cut = s.name.len().min(crate::MAX_SESSION_NAME - suffix.len());
                name = format!("{}{suffix}", s.name.get(..cut).unwrap_or(&s.name));
                n += 1;
            }
            if name != s.name {
                renamed.push((s.name.clone(), name.clone()));
            }
            let range = old.session_range(s.id).unwrap_or(0..0);
            let seq_base = s.seq_base.saturating_add(shift);
            let first = range.start;
            self.push_session(Session {
                id: self.map.sessions().len() as u32,
                name,
                start_unix_ns: s.start_unix_ns,
                seq_base,
            })
            .map_err(|e| rejected(e, first))?;
            for i in range {
                let Some(r) = old.record_at(i) else { break };
                self.insert(r.seq.saturating_add(shift), r.timestamp_ns, r.descriptor)
                    .map_err(|e| rejected(e, i))?;
            }
        }
        let kept = |seq: u64| old.session_of(seq).is_some_and(&keep);
        let links: Vec<Link> = old
            .links()
            .iter()
            .filter(|l| kept(l.seq) && kept(l.to))
            .map(|l| Link { seq: l.seq.saturating_add(shift), to: l.to.saturating_add(shift) })
            .collect();
        for chunk in links.chunks(4096) {
            self.add_links(chunk).map_err(|e| rejected(e, old.len()))?;
        }
        Ok(renamed)
    }

    /// Validates, persists and adds one record, to the map's newest session (a map that has
    /// none first starts one, [`UNNAMED_SESSION`]). `Ok` = acknowledged. An approximate index
    /// that fails to take it (the map is then searched exactly) or to be saved is not a failed
    /// insert: the record is in the file.
    pub fn insert(
        &mut self,
        seq: u64,
        timestamp_ns: u64,
        descriptor: &[f32],
    ) -> Result<(), InsertError> {
        self.map.check_append(seq, descriptor)?;
        if self.map.sessions().is_empty() {
            self.start_session(UNNAMED_SESSION, unix_ns_now())?;
        }
        let session = self.map.sessions().len().saturating_sub(1) as u32;
        self.file.append(session, seq, timestamp_ns, descriptor)?;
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
    /// [`Map::index_appended`]: the approximate index takes the records past its end, on every
    /// core (the mapper calls it once per batch of arrived frames). Not a
    /// durability step: the records are in the file already. A failure leaves the map searched
    /// exactly.
    pub fn index_appended(&mut self) -> Result<(), MapError> {
        self.map.index_appended()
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
        self.sync_records()?;
        self.save_index()
    }
    /// Forces every inserted record to stable storage, the approximate index left as it is
    /// (a service that must go on when the index file cannot be written saves it apart).
    pub fn sync_records(&mut self) -> Result<(), MapFileError> {
        self.file.sync()
    }
}

impl Drop for DurableMap {
    fn drop(&mut self) {
        // Clean close: the index file covers the whole map, so the next open only loads it.
        // (A failure leaves an older index file, which the next open extends or rebuilds.)
        let _ = self.save_index();
    }
}
