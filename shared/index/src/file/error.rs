//! The map file's error type.

use std::io;
use std::path::{Path, PathBuf};

use super::codec::{FORMAT_VERSION, MAGIC};

/// Errors of the map file. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum MapFileError {
    /// An I/O operation failed.
    #[error("map file {path}: {op}: {source}")]
    Io {
        /// The file (or folder) the operation was on.
        path: PathBuf,
        /// What was being done.
        op: &'static str,
        /// What the OS reported.
        source: io::Error,
    },
    /// The file does not start with the map file magic.
    #[error(
        "map file {path}: not a dejavu map file (first bytes {found:02x?}, expected {MAGIC:02x?}); refusing to use or overwrite it"
    )]
    NotAMapFile {
        /// The map file.
        path: PathBuf,
        /// Its first bytes (at most 8).
        found: Vec<u8>,
    },
    /// The file's format version is not one this build reads.
    #[error(
        "map file {path}: format version {found}, this build reads versions 1 to {FORMAT_VERSION}"
    )]
    UnsupportedVersion {
        /// The map file.
        path: PathBuf,
        /// The version in its header.
        found: u32,
    },
    /// The file has an older format version, which this build reads but no longer appends to.
    #[error(
        "map file {path}: format version {found}, this build appends to version {FORMAT_VERSION} only (records carry their session, link entries join places); migrate it to a new file with `dejavu map compact {path} --out NEW_FILE` (every record is kept; a version 1 or 2 file's records become one session, 'unnamed') and point mapper.map_file at NEW_FILE (the file was not modified)"
    )]
    OldVersion {
        /// The map file.
        path: PathBuf,
        /// The version in its header.
        found: u32,
    },
    /// The header is malformed or fails its checksum.
    #[error("map file {path}: bad header: {reason}; refusing to use or overwrite it")]
    BadHeader {
        /// The map file.
        path: PathBuf,
        /// What is wrong with the header.
        reason: String,
    },
    /// The header describes other descriptors than the configuration asks for.
    #[error(
        "map file {path}: {field} is {in_file} in the file but {in_config} in the configuration; use another map file or fix the configuration (the file was not modified)"
    )]
    Mismatch {
        /// The map file.
        path: PathBuf,
        /// The header field that differs (model, layer, dim, projection, precision).
        field: &'static str,
        /// Its value in the file.
        in_file: String,
        /// The value asked for.
        in_config: String,
    },
    /// An entry before the end of the file is corrupt (a valid entry follows it), or an entry
    /// with a valid checksum holds an invalid value (a record, a session, a link).
    #[error(
        "map file {path}: record {index} at byte {offset} is corrupt ({reason}); {valid_before} valid records before it; refusing to start (the file was not modified)"
    )]
    Corrupt {
        /// The map file.
        path: PathBuf,
        /// 0-based number of the bad record.
        index: u64,
        /// Byte offset of the bad record.
        offset: u64,
        /// What is wrong with it.
        reason: String,
        /// Valid records before it.
        valid_before: usize,
    },
    /// A session named (to drop) is not in the file.
    #[error("map file {path}: no session '{name}' (its sessions: {known:?})")]
    NoSuchSession {
        /// The map file.
        path: PathBuf,
        /// The name asked for.
        name: String,
        /// The sessions it has.
        known: Vec<String>,
    },
    /// Two map files to merge hold descriptors that cannot be compared.
    #[error(
        "map files {a} and {b} cannot be merged: {field} is {in_a} in the first and {in_b} in the second (neither file was modified)"
    )]
    MergeMismatch {
        /// The first file.
        a: PathBuf,
        /// The second file.
        b: PathBuf,
        /// The header field that differs (model, layer, dim, projection, precision).
        field: &'static str,
        /// Its value in the first.
        in_a: String,
        /// Its value in the second.
        in_b: String,
    },
    /// Another process holds the file's lock.
    #[error("map file {path}: locked by another process (another mapper is using it)")]
    Locked {
        /// The map file.
        path: PathBuf,
    },
    /// A write failed and was undone: the file still ends at its last whole entry, holding
    /// nothing of the entry, so the same entry may be written again (the disk full, the
    /// process's file-size limit, an I/O error).
    #[error("map file {path}: {op}: {source} (nothing written: the file ends at its last entry)")]
    NotWritten {
        /// The map file.
        path: PathBuf,
        /// What was being written.
        op: &'static str,
        /// What the OS reported.
        source: io::Error,
    },
    /// A previous write failed and the file could not be restored to its last record boundary.
    #[error(
        "map file {path}: unusable after a failed write that could not be undone ({reason}); reopen it to recover"
    )]
    Poisoned {
        /// The map file.
        path: PathBuf,
        /// The failed write and the failed undo.
        reason: String,
    },
}

/// An I/O error of operation `op` on `path`, for `map_err`.
pub(super) fn io_err<'a>(
    path: &'a Path,
    op: &'static str,
) -> impl FnOnce(io::Error) -> MapFileError + 'a {
    move |source| MapFileError::Io { path: path.to_path_buf(), op, source }
}
