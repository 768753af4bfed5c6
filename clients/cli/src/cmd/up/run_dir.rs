//! The run folder: where `dejavu up` writes the effective config every service reads. It lives
//! in the prefix's private folder ([`super::lock::PrefixLock`]), under an unpredictable name
//! (`run-XXXXXX`, mode 0700), the config created new (0600, never through an existing file or
//! link), and is removed when the supervisor ends. Run folders left by a killed supervisor are
//! removed by the next `dejavu up` of the prefix, which holds the lock, so none of them is in
//! use.

use std::io::Write;
use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

/// A run folder, removed on drop.
pub struct RunFolder {
    /// Held for its removal on drop.
    _dir: tempfile::TempDir,
    pub config: PathBuf,
}

impl RunFolder {
    /// Removes stale `run-*` folders in `folder` (the caller holds its lock), then creates a new
    /// one holding `config_text` as `config.toml`.
    pub fn create(folder: &Path, config_text: &str) -> Result<Self> {
        if let Ok(rd) = std::fs::read_dir(folder) {
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with("run-") {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        let dir = tempfile::Builder::new()
            .prefix("run-")
            .permissions(std::fs::Permissions::from_mode(0o700))
            .tempdir_in(folder)
            .with_context(|| format!("create a run folder in {}", folder.display()))?;
        let config = dir.path().join("config.toml");
        let mut f = std::fs::File::options()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&config)
            .with_context(|| format!("create {}", config.display()))?;
        f.write_all(config_text.as_bytes())
            .with_context(|| format!("write {}", config.display()))?;
        Ok(Self { _dir: dir, config })
    }

    #[cfg(test)]
    fn path(&self) -> &Path {
        self._dir.path()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::MetadataExt;

    #[test]
    fn private_unpredictable_and_stale_ones_removed() {
        let parent = tempfile::tempdir().expect("tempdir");
        let stale = parent.path().join("run-stale");
        std::fs::create_dir(&stale).expect("mkdir");
        let keep = parent.path().join("lock");
        std::fs::write(&keep, "1\n").expect("write");

        let a = RunFolder::create(parent.path(), "x = 1\n").expect("first");
        assert!(!stale.exists(), "a stale run folder is removed");
        assert!(keep.exists(), "only run folders are removed");
        assert_eq!(std::fs::metadata(a.path()).expect("stat").mode() & 0o777, 0o700);
        assert_eq!(std::fs::metadata(&a.config).expect("stat").mode() & 0o777, 0o600);
        assert_eq!(std::fs::read_to_string(&a.config).expect("read"), "x = 1\n");
        let path = a.path().to_owned();
        drop(a);
        assert!(!path.exists(), "removed on drop");

        let b = RunFolder::create(parent.path(), "").expect("second");
        let name = b.path().file_name().expect("name").to_string_lossy().into_owned();
        assert!(name.starts_with("run-") && name.len() > "run-".len() + 4, "{name}");
        assert_ne!(b.path(), path, "a new name each run");
    }
}
