//! One run at a time per pipeline: a second `fovea run` of the same pipeline (same output
//! folder, or same lock file) waits for the first or refuses, and never writes alongside it.
//!
//! The guard is an advisory lock (`flock`) on a small file beside what it protects:
//! `<root>/datasets/.<pipeline>.fovea-run.lock` for a pipeline's outputs (in a `--shard K/N` run,
//! `<root>/datasets/<pipeline>/.shard=K.fovea-run.lock`) and `.<x>.lock.yaml.fovea-run.lock`
//! beside the lock file. It lives there, not in `$TMPDIR`, so every run that writes the same
//! folder finds the same file whatever its environment; it sits in the canonical path of its
//! (created) parent folder, so a symlinked and a real path to one folder find it too.
//!
//! A planted file cannot be abused: the guard is opened with `O_NOFOLLOW` (a symlink there is
//! refused, and its target never touched), created with mode 0600, refused unless it is a
//! regular file, and never truncated on open; only the holder writes its pid, at offset 0,
//! after taking the lock. The operating system releases the lock when the process ends however
//! it ends, so a killed run never leaves a stale lock behind. The pid is only for the message.
//!
//! On a network file system shared by several machines `flock` may be local to each machine;
//! there the guard keeps apart the runs of one machine only (`docs/reliability.md`).

use std::fs::{File, TryLockError};
use std::io::{Read, Seek};
use std::os::unix::fs::{FileExt, OpenOptionsExt};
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

/// The guard file for `what` (an output folder or a lock file): `.<name>.fovea-run.lock` in
/// the canonical path of `what`'s parent folder, which is created if missing.
fn guard_path(what: &Path) -> Result<PathBuf, RunLockError> {
    let fail = |message: String| RunLockError::Io {
        path: what.to_path_buf(),
        message,
    };
    let abs = std::path::absolute(what).map_err(|e| fail(e.to_string()))?;
    let (Some(parent), Some(name)) = (abs.parent(), abs.file_name()) else {
        return Err(fail("the path has no parent folder and name".into()));
    };
    if name == ".." {
        return Err(fail("the path ends in `..`".into()));
    }
    std::fs::create_dir_all(parent)
        .map_err(|e| fail(format!("create {}: {e}", parent.display())))?;
    let parent = parent
        .canonicalize()
        .map_err(|e| fail(format!("resolve {}: {e}", parent.display())))?;
    Ok(parent.join(format!(".{}.fovea-run.lock", name.to_string_lossy())))
}

/// Opens (creating if missing) the guard file at `path`: never through a symlink, never
/// truncating, and only a regular file.
fn open_guard(path: &Path) -> std::io::Result<File> {
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .mode(0o600)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK)
        .open(path)
        .map_err(|e| {
            if e.raw_os_error() == Some(libc::ELOOP) {
                std::io::Error::other("it is a symbolic link; fovea does not follow one there")
            } else {
                e
            }
        })?;
    if !file.metadata()?.is_file() {
        return Err(std::io::Error::other("it is not a regular file"));
    }
    Ok(file)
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
    let mut items: Vec<(PathBuf, &PathBuf)> = Vec::new();
    for w in what {
        items.push((guard_path(w)?, w));
    }
    items.sort();
    items.dedup_by(|a, b| a.0 == b.0);
    let mut files = Vec::new();
    for (path, item) in items {
        let io = |e: std::io::Error| RunLockError::Io {
            path: path.clone(),
            message: e.to_string(),
        };
        let mut file = open_guard(&path).map_err(io)?;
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
        // Held now: the pid at offset 0, then the end cut to it (a longer earlier pid).
        let pid = std::process::id().to_string();
        file.write_all_at(pid.as_bytes(), 0).map_err(io)?;
        file.set_len(pid.len() as u64).map_err(io)?;
        files.push(file);
    }
    Ok(RunGuard { _files: files })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("fovea-guard-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_second_guard_is_refused_until_the_first_is_dropped() {
        let dir = tmp("second");
        let what = vec![dir.join("datasets/p")];
        let first = acquire(&what, false).unwrap();
        let err = acquire(&what, false).err().unwrap().to_string();
        assert!(err.contains("another fovea run"), "{err}");
        assert!(
            err.contains(&format!("pid {}", std::process::id())),
            "{err}"
        );
        drop(first);
        let _again = acquire(&what, false).unwrap();
        let guard = dir.join("datasets/.p.fovea-run.lock");
        let meta = std::fs::metadata(&guard).unwrap();
        assert_eq!(meta.permissions().mode() & 0o777, 0o600);
        assert_eq!(
            std::fs::read_to_string(&guard).unwrap(),
            std::process::id().to_string()
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_symlinked_path_to_the_same_folder_finds_the_same_guard() {
        let dir = tmp("alias");
        std::fs::create_dir_all(dir.join("real")).unwrap();
        std::os::unix::fs::symlink(dir.join("real"), dir.join("link")).unwrap();
        let _held = acquire(&[dir.join("real/datasets/p")], false).unwrap();
        let err = acquire(&[dir.join("link/datasets/p")], false)
            .err()
            .unwrap();
        assert!(matches!(err, RunLockError::Busy { .. }), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_symlink_planted_at_the_guard_is_refused_and_its_target_untouched() {
        let dir = tmp("planted");
        std::fs::create_dir_all(dir.join("datasets")).unwrap();
        let victim = dir.join("victim.txt");
        std::fs::write(&victim, "precious").unwrap();
        std::os::unix::fs::symlink(&victim, dir.join("datasets/.p.fovea-run.lock")).unwrap();
        let err = acquire(&[dir.join("datasets/p")], false)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("symbolic link"), "{err}");
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_guard_file_is_never_truncated_by_opening_it() {
        let dir = tmp("keep");
        let what = vec![dir.join("p.lock.yaml")];
        let held = acquire(&what, false).unwrap();
        let guard = dir.join(".p.lock.yaml.fovea-run.lock");
        // A second opener (refused) leaves the holder's pid in place.
        assert!(acquire(&what, false).is_err());
        assert_eq!(
            std::fs::read_to_string(&guard).unwrap(),
            std::process::id().to_string()
        );
        drop(held);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
