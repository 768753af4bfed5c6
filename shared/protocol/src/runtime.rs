//! The per-user private runtime folder: iceoryx2's root (node and service files), the
//! `dejavu up` prefix locks and run folders. `$XDG_RUNTIME_DIR/dejavu` when `XDG_RUNTIME_DIR` is
//! set (an absolute path), else `$TMPDIR/dejavu-<uid>` (`/tmp/dejavu-<uid>`). The folder is
//! created with mode 0700; an existing one is used only when it is a real folder (not a
//! symbolic link), owned by this user and closed to group and others, so another user can
//! neither create it first nor read or plant anything in it (docs/SECURITY.md).

use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// The private runtime folder is missing, foreign or open to others.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// The folder cannot be created.
    #[error("runtime folder {path}: cannot create: {source}")]
    Create {
        /// The folder.
        path: PathBuf,
        /// What creating it said.
        source: std::io::Error,
    },
    /// The folder exists but is not safe to use (a link, another owner, open to others).
    #[error(
        "runtime folder {path}: {problem}; dejavu keeps its shared-memory files and locks only in a folder of its own (remove it, or set XDG_RUNTIME_DIR to a private folder)"
    )]
    Unsafe {
        /// The folder.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
}

/// The private runtime folder, created (0700) when missing and checked when present.
pub fn dir() -> Result<PathBuf, RuntimeError> {
    let path = match std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from) {
        Some(x) if x.is_absolute() => x.join("dejavu"),
        _ => std::env::temp_dir().join(format!("dejavu-{}", euid())),
    };
    private_dir(&path)?;
    Ok(path)
}

/// This process's effective user id.
pub fn euid() -> u32 {
    rustix::process::geteuid().as_raw()
}

/// Creates `path` with mode 0700 (its parent must exist), or checks that the existing entry is
/// a folder (not a link) owned by this user with no group or other permissions.
pub fn private_dir(path: &Path) -> Result<(), RuntimeError> {
    private_dir_of(path, euid())
}

fn private_dir_of(path: &Path, uid: u32) -> Result<(), RuntimeError> {
    match std::fs::DirBuilder::new().mode(0o700).create(path) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(source) => return Err(RuntimeError::Create { path: path.to_owned(), source }),
    }
    let unsafe_dir = |problem: String| RuntimeError::Unsafe { path: path.to_owned(), problem };
    // lstat: a symbolic link planted at the path is refused, never followed
    let m = std::fs::symlink_metadata(path)
        .map_err(|source| RuntimeError::Create { path: path.to_owned(), source })?;
    if m.file_type().is_symlink() {
        return Err(unsafe_dir("is a symbolic link".into()));
    }
    if !m.is_dir() {
        return Err(unsafe_dir("is not a folder".into()));
    }
    if m.uid() != uid {
        return Err(unsafe_dir(format!(
            "is owned by uid {}, not by this user (uid {uid})",
            m.uid()
        )));
    }
    let mode = m.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(unsafe_dir(format!(
            "has mode {mode:04o}, open to group or others (want 0700)"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn creates_private_and_refuses_links_and_open_folders() {
        let t = std::env::temp_dir().join(format!("dejavu-runtime-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&t);
        std::fs::create_dir(&t).expect("test folder");
        let uid = euid();

        let good = t.join("good");
        private_dir_of(&good, uid).expect("created");
        let mode = std::fs::metadata(&good).expect("stat").permissions().mode() & 0o777;
        assert_eq!(mode, 0o700);
        private_dir_of(&good, uid).expect("an existing private folder is accepted");

        let link = t.join("link");
        std::os::unix::fs::symlink(&good, &link).expect("symlink");
        let e = private_dir_of(&link, uid).expect_err("a link is refused");
        assert!(e.to_string().contains("symbolic link"), "{e}");

        let open = t.join("open");
        std::fs::create_dir(&open).expect("mkdir");
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o755)).expect("chmod");
        let e = private_dir_of(&open, uid).expect_err("an open folder is refused");
        assert!(e.to_string().contains("0755"), "{e}");

        let e =
            private_dir_of(&good, uid.wrapping_add(1)).expect_err("a foreign folder is refused");
        assert!(e.to_string().contains("owned by uid"), "{e}");
        let _ = std::fs::remove_dir_all(&t);
    }
}
