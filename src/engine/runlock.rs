//! One run at a time per pipeline: a second `fovea run` of the same pipeline (same output
//! folder, or same lock file) waits for the first or refuses, and never writes alongside it.
//!
//! The guard is an advisory lock (`flock`) on a small file in the system temp folder named
//! after what it protects; the operating system releases it when the process ends however it
//! ends, so a killed run never leaves a stale lock behind. The file holds the owner's pid for
//! the message.

use std::fs::{File, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

/// Held guards; released on drop.
pub struct RunGuard {
    _files: Vec<File>,
}

#[derive(Debug, thiserror::Error)]
pub enum RunLockError {
    #[error(
        "another fovea run{owner} is using {what}; nothing was changed. Wait for it to finish, \
         or pass --wait to start when it does"
    )]
    Busy { what: String, owner: String },
    #[error("cannot take the run lock {path}: {message}")]
    Io { path: PathBuf, message: String },
}

/// The guard file for `what` (an output folder or a lock file, made absolute).
fn guard_path(what: &Path) -> PathBuf {
    let abs = std::path::absolute(what).unwrap_or_else(|_| what.to_path_buf());
    let abs = abs.canonicalize().unwrap_or(abs);
    let h = blake3::hash(abs.to_string_lossy().as_bytes()).to_hex();
    std::env::temp_dir().join(format!("fovea-run-{}.lock", &h[..16]))
}

/// `try_lock`, retried for up to a second while the file says the holder is this process.
///
/// A guard this process just released can still be held for a moment by a child that another
/// thread is starting: between `fork` and `exec` the child shares the lock's open file (std
/// opens it close-on-exec, so `exec` releases it). Seen in the single test binary, whose tests
/// run pipelines and spawn processes on parallel threads. A holder in another process, or one
/// that stays, is refused as before.
fn try_lock_settling(file: &File) -> Result<(), TryLockError> {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(1);
    loop {
        match file.try_lock() {
            Err(TryLockError::WouldBlock) if std::time::Instant::now() < deadline => {
                let mut text = String::new();
                let mut reader = file;
                let _ = reader.rewind();
                let _ = reader.read_to_string(&mut text);
                let _ = reader.rewind();
                if text.trim() != std::process::id().to_string() {
                    return Err(TryLockError::WouldBlock);
                }
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            other => return other,
        }
    }
}

/// Takes the guards of every item of `what` (in a fixed order, so two waiting runs cannot
/// deadlock); with `wait`, blocks until each is free, else refuses at the first held one.
pub fn acquire(what: &[PathBuf], wait: bool) -> Result<RunGuard, RunLockError> {
    let mut items: Vec<(PathBuf, &PathBuf)> = what.iter().map(|w| (guard_path(w), w)).collect();
    items.sort();
    items.dedup_by(|a, b| a.0 == b.0);
    let mut files = Vec::new();
    for (path, item) in items {
        let io = |e: std::io::Error| RunLockError::Io {
            path: path.clone(),
            message: e.to_string(),
        };
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io)?;
        match try_lock_settling(&file) {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) if wait => file.lock().map_err(io)?,
            Err(TryLockError::WouldBlock) => {
                let mut text = String::new();
                let _ = file.read_to_string(&mut text);
                let owner = match text.trim() {
                    "" => String::new(),
                    pid => format!(" (pid {pid})"),
                };
                return Err(RunLockError::Busy {
                    what: item.display().to_string(),
                    owner,
                });
            }
            Err(TryLockError::Error(e)) => return Err(io(e)),
        }
        file.set_len(0).map_err(io)?;
        file.rewind().map_err(io)?;
        write!(file, "{}", std::process::id()).map_err(io)?;
        files.push(file);
    }
    Ok(RunGuard { _files: files })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_guard_is_refused_until_the_first_is_dropped() {
        let what =
            vec![std::env::temp_dir().join(format!("fovea-guard-test-{}", std::process::id()))];
        let first = acquire(&what, false).unwrap();
        let err = acquire(&what, false).err().unwrap().to_string();
        assert!(err.contains("another fovea run"), "{err}");
        assert!(
            err.contains(&format!("pid {}", std::process::id())),
            "{err}"
        );
        drop(first);
        let _again = acquire(&what, false).unwrap();
    }
}
