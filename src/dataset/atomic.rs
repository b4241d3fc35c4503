//! Write-then-rename outputs: a file is written as `<path>.tmp-<host>-<pid>-<nonce>` and renamed
//! to `<path>` only once it is complete, so a crash, an error or a writer dropped without
//! `finish()` never leaves a file under the final name that looks finished. The stage runner
//! decides whether an output may be replaced; by default an existing output is refused.
//!
//! Temporary names carry the host name and a random nonce besides the pid ([`unique_tag`]):
//! in containers many processes share a pid (often 1), and pods of one job may write into one
//! shared folder. The temporary file is created with `O_EXCL` (`create_new`), so even a
//! colliding name is never shared: the writer draws another.

use super::DatasetError;
use std::collections::HashSet;
use std::ffi::OsString;
use std::fs::{File, OpenOptions};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard, PoisonError};

/// Final paths currently being written by a writer of this process: two writers of one process
/// aimed at the same output are a bug, which this set turns into an error instead of a race
/// for the rename.
static LIVE: Mutex<Option<HashSet<PathBuf>>> = Mutex::new(None);

fn live() -> MutexGuard<'static, Option<HashSet<PathBuf>>> {
    // The set stays consistent even if a holder panicked (insert/remove are single calls).
    LIVE.lock().unwrap_or_else(PoisonError::into_inner)
}

/// This machine's host name as a name part: letters, digits and `-` only (a `.` could make a
/// temporary name look like a `.parquet` file), at most 32 characters; `host` if unknown.
/// Read once per process: every temporary file and partial folder is named with it.
fn host_part() -> &'static str {
    static HOST: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    HOST.get_or_init(read_host_part)
}

fn read_host_part() -> String {
    let raw = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_default();
    let part: String = raw
        .trim()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '-'
            }
        })
        .take(32)
        .collect();
    if part.is_empty() {
        "host".to_string()
    } else {
        part
    }
}

/// 64 random bits from the operating system (`/dev/urandom`). Not a data RNG: it only names
/// temporary files and folders and never reaches an output, so the determinism rules do not
/// apply. Without `/dev/urandom`, the time and a counter stand in; `O_EXCL` still keeps names
/// apart.
fn nonce() -> u64 {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let mut bytes = [0u8; 8];
    let from_os = File::open("/dev/urandom").and_then(|mut f| f.read_exact(&mut bytes));
    if from_os.is_ok() {
        return u64::from_le_bytes(bytes);
    }
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let seed = format!(
        "{nanos}-{}-{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    );
    let h = blake3::hash(seed.as_bytes());
    let mut first = [0u8; 8];
    first.copy_from_slice(&h.as_bytes()[..8]);
    u64::from_le_bytes(first)
}

/// A name part no other writer, in this process, another one or on another machine, is
/// expected to use: `<host>-<pid>-<nonce>` (nonce 16 hex digits). Callers still create what
/// they name exclusively.
pub(crate) fn unique_tag() -> String {
    format!("{}-{}-{:016x}", host_part(), std::process::id(), nonce())
}

/// A fresh temporary name for `path`: `<path>.tmp-<host>-<pid>-<nonce>`.
pub(crate) fn temp_path(path: &Path) -> PathBuf {
    let mut name = OsString::from(path.as_os_str());
    name.push(format!(".tmp-{}", unique_tag()));
    PathBuf::from(name)
}

/// An output being written: owns the temporary file's name and removes the file when dropped
/// unless [`AtomicOutput::commit`] renamed it into place.
#[derive(Debug)]
pub(crate) struct AtomicOutput {
    path: PathBuf,
    temp: PathBuf,
    overwrite: bool,
    committed: bool,
    /// Whether `temp` is this writer's file (only then is it removed on drop).
    created: bool,
}

impl AtomicOutput {
    /// Checks that `path` may be written, creates its parent folder and creates a temporary
    /// file under a fresh name, exclusively (`O_EXCL`; a name taken is drawn again).
    pub(crate) fn create(
        path: &Path,
        overwrite: bool,
    ) -> Result<(AtomicOutput, File), DatasetError> {
        if !overwrite && path.exists() {
            return Err(DatasetError::AlreadyExists {
                path: path.to_path_buf(),
            });
        }
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)
                .map_err(|e| DatasetError::io(parent, "create folder", e))?;
        }
        if !live()
            .get_or_insert_with(HashSet::new)
            .insert(path.to_path_buf())
        {
            return Err(DatasetError::Busy {
                path: path.to_path_buf(),
            });
        }
        // From here on the guard exists, so every early return below unregisters the name.
        let mut guard = AtomicOutput {
            path: path.to_path_buf(),
            temp: temp_path(path),
            overwrite,
            committed: false,
            created: false,
        };
        let mut tries = 0;
        let file = loop {
            match OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&guard.temp)
            {
                Ok(f) => break f,
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && tries < 8 => {
                    tries += 1;
                    guard.temp = temp_path(path);
                }
                Err(e) => {
                    return Err(DatasetError::io(&guard.temp, "create temporary file", e));
                }
            }
        };
        guard.created = true;
        Ok((guard, file))
    }

    /// The final path.
    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    /// The temporary path being written.
    pub(crate) fn temp(&self) -> &Path {
        &self.temp
    }

    /// Makes the complete file durable and renames it into place. `file` must be the handle
    /// returned by [`AtomicOutput::create`], with everything written.
    pub(crate) fn commit(mut self, file: File) -> Result<(), DatasetError> {
        // Data on disk before the name: after a power cut the final name must not point at a
        // file whose blocks never made it.
        file.sync_all()
            .map_err(|e| DatasetError::io(&self.temp, "sync", e))?;
        note_synced(&self.temp);
        drop(file);
        // Checked again because another process may have created the output meanwhile.
        if !self.overwrite && self.path.exists() {
            return Err(DatasetError::AlreadyExists {
                path: self.path.clone(),
            });
        }
        std::fs::rename(&self.temp, &self.path)
            .map_err(|e| DatasetError::io(&self.path, "rename into place", e))?;
        self.committed = true;
        if let Some(parent) = self.path.parent().filter(|p| !p.as_os_str().is_empty()) {
            // Persists the rename itself.
            sync_dir(parent)?;
        }
        Ok(())
    }
}

#[cfg(test)]
thread_local! {
    /// Every path this thread synced, in order: lets tests check what a commit makes durable
    /// (a power cut cannot be simulated in a test).
    pub(crate) static SYNCED: std::cell::RefCell<Vec<PathBuf>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

fn note_synced(_path: &Path) {
    #[cfg(test)]
    SYNCED.with(|s| s.borrow_mut().push(_path.to_path_buf()));
}

/// Flushes a folder's entries (names created, renamed or removed in it) to disk, so that a
/// rename survives a power cut. File systems that cannot sync a folder (they answer "invalid
/// argument" or "unsupported") are taken to persist names themselves; any other failure is an
/// error.
pub(crate) fn sync_dir(dir: &Path) -> Result<(), DatasetError> {
    let result = File::open(dir).and_then(|d| d.sync_all());
    note_synced(dir);
    match result {
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::InvalidInput | std::io::ErrorKind::Unsupported
            ) =>
        {
            Ok(())
        }
        other => other.map_err(|e| DatasetError::io(dir, "sync folder", e)),
    }
}

/// Flushes a finished file's data to disk (for files a writer that does not sync made, such as
/// a network's `.safetensors`).
pub(crate) fn sync_file(path: &Path) -> Result<(), DatasetError> {
    note_synced(path);
    File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| DatasetError::io(path, "sync", e))
}

impl Drop for AtomicOutput {
    fn drop(&mut self) {
        if !self.committed && self.created {
            // Nothing to report to.
            let _ = std::fs::remove_file(&self.temp);
        }
        if let Some(set) = live().as_mut() {
            set.remove(&self.path);
        }
    }
}

/// Replaces `path` with `bytes` atomically: written under the temporary name, synced, renamed.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    use std::io::Write;
    let (out, mut file) = AtomicOutput::create(path, true)?;
    file.write_all(bytes)
        .map_err(|e| DatasetError::io(out.temp(), "write", e))?;
    out.commit(file)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn scratch(name: &str) -> crate::dataset::tests::Scratch {
        crate::dataset::tests::Scratch::new(&format!("atomic-{name}"))
    }

    #[test]
    fn temp_names_carry_host_pid_and_a_nonce_and_differ_each_time() {
        let a = temp_path(Path::new("/a/b/train.parquet"));
        let b = temp_path(Path::new("/a/b/train.parquet"));
        assert_ne!(a, b, "a fresh nonce each time");
        let name = a.file_name().unwrap().to_string_lossy().into_owned();
        let tag = name.strip_prefix("train.parquet.tmp-").unwrap();
        let parts: Vec<&str> = tag.rsplitn(3, '-').collect();
        assert_eq!(parts.len(), 3, "{name}");
        assert_eq!(parts[0].len(), 16, "64-bit nonce: {name}");
        assert_eq!(parts[1], std::process::id().to_string(), "{name}");
        assert!(
            !parts[2].is_empty() && !parts[2].contains('.'),
            "host: {name}"
        );
        assert_ne!(a.extension().unwrap(), "parquet");
    }

    #[test]
    fn another_writer_with_the_same_pid_keeps_its_temporary_file() {
        let dir = scratch("samepid");
        let path = dir.join("x.parquet");
        // What a writer in another container with this pid (and host name) is writing.
        let pid_only = dir.join(format!("x.parquet.tmp-{}", std::process::id()));
        let same_host = temp_path(&path);
        for f in [&pid_only, &same_host] {
            std::fs::write(f, b"theirs").unwrap();
        }
        let (out, file) = AtomicOutput::create(&path, false).unwrap();
        assert!(out.temp() != pid_only && out.temp() != same_host);
        drop(file);
        drop(out);
        let (out, mut file) = AtomicOutput::create(&path, false).unwrap();
        file.write_all(b"mine").unwrap();
        out.commit(file).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"mine");
        for f in [&pid_only, &same_host] {
            assert_eq!(std::fs::read(f).unwrap(), b"theirs", "{}", f.display());
        }
    }

    #[test]
    fn dropped_output_leaves_nothing() {
        let dir = scratch("drop");
        let path = dir.join("x.parquet");
        let (out, mut file) = AtomicOutput::create(&path, false).unwrap();
        file.write_all(b"partial").unwrap();
        let temp = out.temp().to_path_buf();
        assert!(temp.exists());
        drop(file);
        drop(out);
        assert!(!temp.exists());
        assert!(!path.exists());
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
    }

    #[test]
    fn commit_renames_and_refuses_existing() {
        let dir = scratch("commit");
        let path = dir.join("sub").join("x.parquet");
        let (out, mut file) = AtomicOutput::create(&path, false).unwrap();
        file.write_all(b"done").unwrap();
        out.commit(file).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"done");
        assert_eq!(
            std::fs::read_dir(path.parent().unwrap()).unwrap().count(),
            1,
            "no temp left"
        );

        let err = AtomicOutput::create(&path, false).unwrap_err();
        assert!(matches!(err, DatasetError::AlreadyExists { .. }), "{err}");

        let (out, mut file) = AtomicOutput::create(&path, true).unwrap();
        file.write_all(b"again").unwrap();
        out.commit(file).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"again");
    }

    #[test]
    fn second_writer_of_same_output_is_refused() {
        let dir = scratch("busy");
        let path = dir.join("x.parquet");
        let (first, _file) = AtomicOutput::create(&path, false).unwrap();
        let err = AtomicOutput::create(&path, false).unwrap_err();
        assert!(matches!(err, DatasetError::Busy { .. }), "{err}");
        drop(first);
        // Released on drop: the name is free again.
        let (_again, _file) = AtomicOutput::create(&path, false).unwrap();
    }
}
