//! Sessions: the runs a map was built in. Every record belongs to one session; a map's sessions
//! follow each other (a session's records are contiguous, and its seqs all come after the
//! previous session's), and the loop-closure rule's exclusion window applies within a session
//! only: a place of another session is always a candidate (`docs/MAPFILE.md`, Sessions;
//! `docs/algorithms/sequence.md`, Sessions).

use std::fmt;

/// Longest session name, in bytes.
pub const MAX_SESSION_NAME: usize = 64;

/// The name of the one session of a map written before sessions existed (format versions 1
/// and 2), and of a session started without a name.
pub const UNNAMED_SESSION: &str = "unnamed";

/// A session of the map.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Session {
    /// Its id: its position in the map's session table (0, 1, ...), the id its records carry.
    pub id: u32,
    /// Its name (see [`validate_session_name`]), unique in the map.
    pub name: String,
    /// When it was started, ns since the Unix epoch (UTC).
    pub start_unix_ns: u64,
    /// The seq its frame 0 is stored as: the session's frames are stored as `seq_base + n`
    /// (its seqs all exceed the previous session's).
    pub seq_base: u64,
}

/// A session name that cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("session name {name:?}: {reason}")]
pub struct SessionNameError {
    /// The name refused.
    pub name: String,
    /// Why.
    pub reason: String,
}

/// Checks a session name: 1 to [`MAX_SESSION_NAME`] bytes of ASCII letters, digits and
/// `-_.:+@`, starting with a letter or digit (a UTC time stamp such as `2026-12-24T01:23:45Z`
/// is one).
pub fn validate_session_name(name: &str) -> Result<(), SessionNameError> {
    let bad = |reason: String| Err(SessionNameError { name: name.to_owned(), reason });
    if name.is_empty() {
        return bad("it is empty".into());
    }
    if name.len() > MAX_SESSION_NAME {
        return bad(format!("it is {} bytes long, at most {MAX_SESSION_NAME} allowed", name.len()));
    }
    if let Some(c) = name.chars().find(|c| !(c.is_ascii_alphanumeric() || "-_.:+@".contains(*c))) {
        return bad(format!("it holds {c:?}: use ASCII letters, digits and - _ . : + @ only"));
    }
    if !name.starts_with(|c: char| c.is_ascii_alphanumeric()) {
        return bad("it must start with a letter or a digit".into());
    }
    Ok(())
}

impl fmt::Display for Session {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "session {} '{}'", self.id, self.name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_checked() {
        for ok in ["a", "2026-12-24T01:23:45Z", "run_7.b+c@d", &"x".repeat(64)] {
            assert_eq!(validate_session_name(ok), Ok(()), "{ok}");
        }
        for bad in ["", "a b", "-a", "é", "a/b", &"x".repeat(65), "a\n"] {
            let e = validate_session_name(bad).expect_err(bad);
            assert_eq!(e.name, bad);
            assert!(!e.reason.is_empty());
        }
    }
}
