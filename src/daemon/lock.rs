//! One daemon per state directory: an exclusive lock on
//! `<state>/<instrument>/lock`, held for the life of the process and
//! released by the kernel however the process ends (even `kill -9`), so a
//! stale lock never blocks a restart.

use std::fmt;
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

/// Held while the daemon runs; dropping it releases the lock.
pub(crate) struct InstanceLock {
    _file: File,
}

/// Why the lock could not be taken.
#[derive(Debug)]
pub(crate) enum LockError {
    /// Another process holds it (its pid, as it wrote it, if readable).
    Held { path: PathBuf, pid: Option<u32> },
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
}

impl fmt::Display for LockError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LockError::Held { path, pid } => {
                let who = pid.map_or_else(|| "another process".to_string(), |p| format!("pid {p}"));
                write!(
                    f,
                    "another freeformd ({who}) is already running on this state directory (it holds {}); stop it first, or give this instance its own [state] dir or [instrument] name",
                    path.display()
                )
            }
            LockError::Io { path, error } => {
                write!(f, "cannot lock {}: {error}", path.display())
            }
        }
    }
}

impl std::error::Error for LockError {}

impl InstanceLock {
    /// Takes the lock of `state_dir` (which must exist) without waiting.
    pub(crate) fn acquire(state_dir: &Path) -> Result<InstanceLock, LockError> {
        let path = state_dir.join("lock");
        let io = |error| LockError::Io {
            path: path.clone(),
            error,
        };
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut text = String::new();
                let _ = file.read_to_string(&mut text);
                return Err(LockError::Held {
                    path: path.clone(),
                    pid: text.trim().parse().ok(),
                });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
        }
        // The holder's pid, for the message a second instance prints.
        file.set_len(0).map_err(io)?;
        file.rewind().map_err(io)?;
        writeln!(file, "{}", std::process::id()).map_err(io)?;
        Ok(InstanceLock { _file: file })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_the_same_directory_is_refused_naming_the_holder() {
        let dir = std::env::temp_dir().join(format!("freeformd-lock-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let first = InstanceLock::acquire(&dir).unwrap();
        let e = InstanceLock::acquire(&dir).err().unwrap().to_string();
        assert!(
            e.contains(&format!("pid {}", std::process::id())) && e.contains("already running"),
            "{e}"
        );
        drop(first);
        assert!(InstanceLock::acquire(&dir).is_ok());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
