//! Write-then-rename outputs: a file is written as `<path>.tmp-<pid>` and renamed to `<path>`
//! only once it is complete, so a crash, an error or a writer dropped without `finish()` never
//! leaves a file under the final name that looks finished. The stage runner decides whether an
//! output may be replaced; by default an existing output is refused.

use super::DatasetError;
use std::collections::HashSet;
use std::ffi::OsString;
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard, PoisonError};

/// Temporary paths currently open by a writer of this process. The temp name carries only the
/// pid, so two writers of one process aimed at the same output would share it; this set turns
/// that bug into an error instead of two writers interleaving bytes in one file.
static LIVE: Mutex<Option<HashSet<PathBuf>>> = Mutex::new(None);

fn live() -> MutexGuard<'static, Option<HashSet<PathBuf>>> {
    // The set stays consistent even if a holder panicked (insert/remove are single calls).
    LIVE.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The temporary name of `path` for this process: `<path>.tmp-<pid>`.
pub(crate) fn temp_path(path: &Path) -> PathBuf {
    let mut name = OsString::from(path.as_os_str());
    name.push(format!(".tmp-{}", std::process::id()));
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
}

impl AtomicOutput {
    /// Checks that `path` may be written, creates its parent folder and opens the temporary
    /// file. A leftover temp file of the same name can only come from a dead process that had
    /// this pid (this process's own live writers are tracked), so it is truncated.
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
        let temp = temp_path(path);
        if !live().get_or_insert_with(HashSet::new).insert(temp.clone()) {
            return Err(DatasetError::Busy {
                path: path.to_path_buf(),
            });
        }
        // From here on the guard exists, so every early return below unregisters the name.
        let guard = AtomicOutput {
            path: path.to_path_buf(),
            temp,
            overwrite,
            committed: false,
        };
        let file = OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .open(&guard.temp)
            .map_err(|e| DatasetError::io(&guard.temp, "create temporary file", e))?;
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
        if !self.committed {
            // Nothing to report to: the file may not exist if creation failed half-way.
            let _ = std::fs::remove_file(&self.temp);
        }
        if let Some(set) = live().as_mut() {
            set.remove(&self.temp);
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
    fn temp_name_is_path_plus_pid() {
        let t = temp_path(Path::new("/a/b/train.parquet"));
        assert_eq!(
            t,
            PathBuf::from(format!("/a/b/train.parquet.tmp-{}", std::process::id()))
        );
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
        assert!(!temp_path(&path).exists());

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
