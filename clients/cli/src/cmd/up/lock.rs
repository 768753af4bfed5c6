//! One pipeline per `system.prefix`: an exclusive `flock` on
//! `<runtime>/pipelines/<prefix>/lock` (the private runtime folder of
//! [`dejavu_protocol::runtime`]), holding the supervisor's pid. The services inherit the lock,
//! so it is free only once every process of the pipeline is gone, and the kernel frees it when
//! they die, however they die. A second `dejavu up` with the same prefix is refused naming the
//! prefix and the holder's pid; after a killed supervisor it waits for the dying services
//! (they get SIGTERM with it) and then starts.

use std::fs::File;
use std::io::{Read, Seek, Write};
use std::os::fd::{AsRawFd, RawFd};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

/// How long a new `dejavu up` waits for the services of a killed one to exit.
const WAIT_FOR_ORPHANS: Duration = Duration::from_secs(15);

/// The held lock of one prefix and its folder (where the run folders live).
pub struct PrefixLock {
    file: File,
    pub folder: PathBuf,
}

/// `prefix` as one file name: `/` (allowed in prefixes) becomes `%` (which is not).
fn folder_name(prefix: &str) -> String {
    format!("pipeline-{}", prefix.replace('/', "%"))
}

impl PrefixLock {
    /// Takes the lock of `prefix` under `runtime`, or says who holds it.
    pub fn acquire(runtime: &Path, prefix: &str) -> Result<Self> {
        let pipelines = runtime.join("pipelines");
        dejavu_protocol::runtime::private_dir(&pipelines)?;
        let folder = pipelines.join(folder_name(prefix));
        dejavu_protocol::runtime::private_dir(&folder)?;
        let path = folder.join("lock");
        // O_NOFOLLOW: a link planted at the lock's path is refused, never written through
        let mut file = File::options()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o600)
            .custom_flags(libc::O_NOFOLLOW)
            .open(&path)
            .with_context(|| {
                format!("open the lock of system.prefix '{prefix}': {}", path.display())
            })?;
        let started = Instant::now();
        let mut told = false;
        loop {
            match file.try_lock() {
                Ok(()) => break,
                Err(std::fs::TryLockError::Error(e)) => {
                    return Err(e).with_context(|| format!("lock {}", path.display()));
                }
                Err(std::fs::TryLockError::WouldBlock) => {}
            }
            let holder = holder_pid(&mut file);
            let alive = holder.is_some_and(|p| Path::new(&format!("/proc/{p}")).exists());
            let who = holder.map_or("a dejavu up".to_owned(), |p| format!("dejavu up pid {p}"));
            if alive {
                bail!(
                    "system.prefix '{prefix}' is in use: another pipeline ({who}) holds {}; stop it, or give this config another system.prefix",
                    path.display()
                );
            }
            if started.elapsed() > WAIT_FOR_ORPHANS {
                bail!(
                    "system.prefix '{prefix}': the services of a stopped pipeline ({who}, gone) still hold {} after {} s; stop them (fuser {})",
                    path.display(),
                    WAIT_FOR_ORPHANS.as_secs(),
                    path.display()
                );
            }
            if !told {
                eprintln!(
                    "[up] system.prefix '{prefix}': waiting for the services of the stopped {who} to exit"
                );
                told = true;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        file.set_len(0).with_context(|| format!("write {}", path.display()))?;
        file.rewind().with_context(|| format!("write {}", path.display()))?;
        writeln!(file, "{}", std::process::id())
            .with_context(|| format!("write {}", path.display()))?;
        Ok(Self { file, folder })
    }

    /// The lock's descriptor, for the services to inherit.
    pub fn fd(&self) -> RawFd {
        self.file.as_raw_fd()
    }
}

fn holder_pid(file: &mut File) -> Option<u32> {
    let mut text = String::new();
    file.rewind().ok()?;
    file.read_to_string(&mut text).ok()?;
    text.trim().parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_held_prefix_is_refused_naming_it_and_the_pid() {
        let dir = tempfile::tempdir().expect("tempdir");
        let held = PrefixLock::acquire(dir.path(), "a/b").expect("first");
        // a second open file description conflicts with the first, as another process would
        let e = PrefixLock::acquire(dir.path(), "a/b").err().expect("second refused").to_string();
        assert!(e.contains("'a/b'"), "{e}");
        assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
        PrefixLock::acquire(dir.path(), "a/c").expect("another prefix is free");
        drop(held);
        PrefixLock::acquire(dir.path(), "a/b").expect("free again once dropped");
    }

    #[test]
    fn prefixes_map_to_distinct_single_names() {
        assert_eq!(folder_name("a/b"), "pipeline-a%b");
        assert_ne!(folder_name(".."), "..");
        assert!(!folder_name("x/../y").contains('/'));
    }
}
