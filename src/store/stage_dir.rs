//! A stage folder while it is written, and how it avoids leaving half-written or clobbered
//! outputs.
//!
//! A stage writes every file into a hidden partial folder
//! `datasets/<pipeline>/.<stage>.partial-<host>-<pid>-<nonce>` and, when all are complete, writes
//! its manifest (`fovea-stage.json`) and swaps the folder into place. A crash or Ctrl-C therefore
//! leaves at most a hidden partial folder (removed by the next run), never a stage folder that
//! looks finished.
//!
//! The partial folder's name carries the host name and a random nonce besides the pid
//! (`dataset::atomic::unique_tag`), because containers share pids, and it is created
//! exclusively. Its writer holds a `flock` on `<partial>.lock` beside it, taken before the folder
//! is made and released (the file removed) only after the folder is swapped in or removed. So
//! [`recover`] takes a partial folder to be dead, and rolls it forward or removes it, only if it
//! can take that lock, or the folder has no lock file (a writer killed before it made one, or
//! a fovea before this scheme); a folder whose writer lives, in this process, another one, or on
//! another machine sharing the folder through a file system with working `flock`, is left alone.
//! A lock file whose folder is gone (its writer killed between the two removals or the two
//! creations) is removed if its lock is free; a writer checks after locking that its lock file
//! is still the one at its name, and starts over with a new name if it is not, so that removal
//! never leaves a live writer without its lock file. An existing stage folder is replaced only if
//! fovea made it (its manifest lists every file in it); anything else there is a user's data,
//! and the stage refuses to touch it unless asked to with `--force`.
//!
//! The swap over an existing folder takes two renames (`<stage>` to `.<stage>.old`, then the
//! partial folder to `<stage>`) and a removal, with the parent folder synced after each, and
//! every file and folder of the partial one synced before the first. [`recover`] brings a
//! folder back from a kill or power cut at any point of it: a partial folder whose manifest
//! verifies is rolled forward if the stage folder is missing, else the old folder is put back;
//! a stale old folder is removed. Every run (and [`StageDir::begin_in`]) recovers first, so an
//! interrupted swap never blocks the next one.

use super::{hash_file, io, plain_name, unlisted_files, Manifest, OutputError, MANIFEST};
use crate::dataset::atomic::{sync_dir, sync_file, unique_tag};
use std::fs::{File, TryLockError};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

/// Fault injection for tests: when this environment variable names a point of the folder swap,
/// [`StageDir::commit`] aborts the process there, as a kill or power cut would: `manifest`
/// (manifest written, nothing renamed), `old` (the previous folder moved aside), `new` (the new
/// folder in place, the old one still there), `remove` (the old folder partly removed).
pub const FAULT_ABORT_IN_SWAP: &str = "FOVEA_FAULT_ABORT_IN_SWAP";

fn fault_point(point: &str) {
    if std::env::var_os(FAULT_ABORT_IN_SWAP).is_some_and(|v| v == point) {
        eprintln!("{FAULT_ABORT_IN_SWAP}={point}: aborting in the folder swap");
        std::process::abort();
    }
}

/// `<parent>/.<name>.old`: where a commit parks the folder it replaces until the new one is in
/// place.
fn old_dir(parent: &Path, name: &str) -> PathBuf {
    parent.join(format!(".{name}.old"))
}

/// The prefix of the partial folders of `<parent>/<name>`.
fn partial_prefix(name: &str) -> String {
    format!(".{name}.partial-")
}

/// `<partial>.lock`: the file whose `flock` a partial folder's writer holds while it lives.
fn owner_lock_path(partial: &Path) -> PathBuf {
    let mut name = partial.as_os_str().to_owned();
    name.push(".lock");
    PathBuf::from(name)
}

/// Whether a partial folder's writer is still at work.
enum Owner {
    /// Its lock is held: leave the folder alone.
    Alive,
    /// Its lock was free (now held here, until the folder is gone) or it has no lock file.
    Gone(Option<File>),
}

fn owner_of(partial: &Path) -> Owner {
    let lock = owner_lock_path(partial);
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK)
        .open(&lock);
    match file {
        Err(_) => Owner::Gone(None),
        Ok(f) => match f.try_lock() {
            Ok(()) => Owner::Gone(Some(f)),
            Err(TryLockError::WouldBlock) => Owner::Alive,
            // A file system without flock: nothing can be known of the owner, so the folder
            // is taken to be dead, as before locks were used (the run lock still applies).
            Err(TryLockError::Error(_)) => Owner::Gone(None),
        },
    }
}

/// Whether `path` still names the open file `file` (same device and inode).
fn same_file(file: &File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (file.metadata(), std::fs::symlink_metadata(path)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

/// A new partial folder for `<parent>/<name>` and the held lock of its writer: the lock file
/// is created exclusively and locked first, then the folder is made (exclusively too); a name
/// taken is drawn again.
fn new_partial(parent: &Path, name: &str) -> Result<(PathBuf, File), OutputError> {
    let mut tries = 0;
    loop {
        tries += 1;
        let partial = parent.join(format!("{}{}", partial_prefix(name), unique_tag()));
        let lock_path = owner_lock_path(&partial);
        let taken = |e: &std::io::Error| e.kind() == std::io::ErrorKind::AlreadyExists;
        let lock = match std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .mode(0o600)
            .custom_flags(libc::O_NOFOLLOW)
            .open(&lock_path)
        {
            Ok(f) => f,
            Err(e) if taken(&e) && tries < 8 => continue,
            Err(e) => return Err(io(&lock_path)(e)),
        };
        lock.lock().map_err(io(&lock_path))?;
        if !same_file(&lock, &lock_path) {
            // A recover removed the file between its creation and the lock: draw again.
            continue;
        }
        match std::fs::create_dir(&partial) {
            Ok(()) => return Ok((partial, lock)),
            Err(e) => {
                let _ = std::fs::remove_file(&lock_path);
                if !(taken(&e) && tries < 8) {
                    return Err(io(&partial)(e));
                }
            }
        }
    }
}

/// What [`recover`] did to a folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Recovery {
    /// Nothing was interrupted.
    Clean,
    /// A finished partial folder (its manifest verifies) was moved into place.
    RolledForward,
    /// The swap had moved the previous folder aside but no finished partial folder was there:
    /// the previous folder was put back.
    RolledBack,
    /// The new folder was in place; the old one left behind was removed.
    RemovedStale,
}

/// Whether a partial folder is complete: its manifest reads and every file it lists has the
/// recorded size and BLAKE3.
fn verifies(dir: &Path) -> bool {
    let Ok(m) = Manifest::read(dir) else {
        return false;
    };
    m.files.iter().all(|(name, bytes)| {
        let p = dir.join(name);
        std::fs::metadata(&p).is_ok_and(|meta| meta.is_file() && meta.len() == *bytes)
            && m.hashes
                .get(name)
                .is_some_and(|h| hash_file(&p).ok().as_ref() == Some(h))
    })
}

/// Finishes or undoes a swap of `<parent>/<name>` that a kill or power cut interrupted (see the
/// module doc), and removes the partial folders crashed runs left: those whose writer no
/// longer holds its lock. Must run under the pipeline's run lock, like a commit.
pub(crate) fn recover(parent: &Path, name: &str) -> Result<Recovery, OutputError> {
    let final_dir = parent.join(plain_name(name)?);
    let old = old_dir(parent, name);
    let prefix = partial_prefix(name);
    let mut partials: Vec<PathBuf> = Vec::new();
    // The locks of the dead writers' folders, held until those folders are gone.
    let mut held: Vec<(PathBuf, File)> = Vec::new();
    if let Ok(entries) = std::fs::read_dir(parent) {
        for e in entries.flatten() {
            let file_name = e.file_name().to_string_lossy().into_owned();
            if !file_name.starts_with(&prefix) {
                continue;
            }
            let p = e.path();
            if !e.file_type().is_ok_and(|t| t.is_dir()) {
                // A lock file whose folder is gone, if its lock is free (module doc).
                if let Some(folder) = file_name.strip_suffix(".lock") {
                    let folder = parent.join(folder);
                    if !folder.exists() {
                        if let Owner::Gone(Some(lock)) = owner_of(&folder) {
                            held.push((p, lock));
                        }
                    }
                }
                continue;
            }
            match owner_of(&p) {
                Owner::Alive => {}
                Owner::Gone(lock) => {
                    if let Some(lock) = lock {
                        held.push((owner_lock_path(&p), lock));
                    }
                    partials.push(p);
                }
            }
        }
    }
    let mut done = Recovery::Clean;
    if !final_dir.exists() {
        // The finished partial folder with the newest manifest.
        let newest = partials.iter().filter(|p| verifies(p)).max_by_key(|p| {
            std::fs::metadata(p.join(MANIFEST))
                .and_then(|m| m.modified())
                .unwrap_or(std::time::UNIX_EPOCH)
        });
        if let Some(newest) = newest {
            std::fs::rename(newest, &final_dir).map_err(io(newest))?;
            sync_dir(parent)?;
            done = Recovery::RolledForward;
        } else if old.exists() {
            std::fs::rename(&old, &final_dir).map_err(io(&old))?;
            sync_dir(parent)?;
            done = Recovery::RolledBack;
        }
    }
    let mut removed = false;
    for p in partials.iter().filter(|p| p.exists()) {
        std::fs::remove_dir_all(p).map_err(io(p))?;
        removed = true;
    }
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io(&old))?;
        removed = true;
        if done == Recovery::Clean {
            done = Recovery::RemovedStale;
        }
    }
    for (path, _lock) in held {
        let _ = std::fs::remove_file(path);
    }
    if removed {
        sync_dir(parent)?;
    }
    Ok(done)
}

/// Syncs every file and folder under `dir` (and `dir`), so that nothing a writer left in the
/// page cache is lost once names point at it.
fn sync_tree(dir: &Path) -> Result<(), OutputError> {
    for e in std::fs::read_dir(dir).map_err(io(dir))?.flatten() {
        let p = e.path();
        if std::fs::metadata(&p).map_err(io(&p))?.is_dir() {
            sync_tree(&p)?;
        } else {
            sync_file(&p)?;
        }
    }
    Ok(sync_dir(dir)?)
}

/// The folder of one stage's outputs while it is being written.
pub(crate) struct StageDir {
    final_dir: PathBuf,
    partial_dir: PathBuf,
    /// The writer's lock on `<partial>.lock` (module doc), held until the folder is gone.
    owner: Option<File>,
    committed: bool,
}

impl StageDir {
    /// Prepares one shard's folder `<stage_dir>/<shard>/` (`shard=K`), a Hive-style partition
    /// of the stage. The stage folder may hold other shards (and the manifest `fovea merge`
    /// writes) but not an unsharded run's files, unless `force`.
    pub(super) fn begin_shard(
        stage_dir: &Path,
        shard: &str,
        force: bool,
    ) -> Result<StageDir, OutputError> {
        if stage_dir.exists() && !force {
            let mut loose = Vec::new();
            for e in std::fs::read_dir(stage_dir)
                .map_err(io(stage_dir))?
                .flatten()
            {
                let n = e.file_name().to_string_lossy().into_owned();
                let is_shard = n.starts_with("shard=") && e.path().is_dir();
                let partial = n.starts_with('.') && n.contains(".partial-");
                if !is_shard && !partial && n != MANIFEST {
                    loose.push(n);
                }
            }
            if !loose.is_empty() {
                loose.sort();
                return Err(OutputError::Foreign {
                    path: stage_dir.to_path_buf(),
                    files: format!("{} (not shard folders)", loose.join(", ")),
                });
            }
        }
        StageDir::begin_in(stage_dir, plain_name(shard)?, force)
    }

    /// Prepares the folder `<parent>/<name>/`: refuses one that holds files fovea did not
    /// write (unless `force`), removes partial folders of crashed runs, creates a new partial
    /// folder.
    pub(super) fn begin_in(
        parent: &Path,
        name: &str,
        force: bool,
    ) -> Result<StageDir, OutputError> {
        let final_dir = parent.join(plain_name(name)?);
        // An interrupted swap first: a stale `.<name>.old` would make the next swap fail.
        recover(parent, name)?;
        if final_dir.exists() && !force {
            check_owned(&final_dir)?;
        }
        std::fs::create_dir_all(parent).map_err(io(parent))?;
        let (partial_dir, owner) = new_partial(parent, name)?;
        Ok(StageDir {
            final_dir,
            partial_dir,
            owner: Some(owner),
            committed: false,
        })
    }

    /// Where to write the stage's file `name` (a plain file name) while the stage runs.
    pub(crate) fn file(&self, name: &str) -> Result<PathBuf, OutputError> {
        Ok(self.partial_dir.join(plain_name(name)?))
    }

    /// The folder being written (for writers that take a folder).
    pub(crate) fn partial(&self) -> &Path {
        &self.partial_dir
    }

    /// Writes the manifest (file sizes filled in here) and moves the outputs into place.
    pub(crate) fn commit(mut self, mut manifest: Manifest) -> Result<PathBuf, OutputError> {
        manifest.files = files_under(&self.partial_dir)?;
        manifest.hashes.clear();
        for (n, _) in &manifest.files {
            let p = self.partial_dir.join(n);
            manifest.hashes.insert(n.clone(), hash_file(&p)?);
        }
        // Data before names: every file (report pages, networks, ... written by code that does
        // not sync) is on disk before the manifest says the folder is finished.
        sync_tree(&self.partial_dir)?;
        manifest.write(&self.partial_dir)?;
        fault_point("manifest");
        let parent = self
            .final_dir
            .parent()
            .ok_or_else(|| OutputError::Escapes {
                name: self.final_dir.display().to_string(),
            })?
            .to_path_buf();
        let name = self
            .final_dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if self.final_dir.exists() {
            let old = old_dir(&parent, &name);
            if old.exists() {
                // Left by a crash after a swap; the stage folder is the newer one.
                std::fs::remove_dir_all(&old).map_err(io(&old))?;
            }
            std::fs::rename(&self.final_dir, &old).map_err(io(&self.final_dir))?;
            sync_dir(&parent)?;
            fault_point("old");
            if let Err(e) = std::fs::rename(&self.partial_dir, &self.final_dir) {
                // Put the previous outputs back rather than leave the stage without a folder.
                let _ = std::fs::rename(&old, &self.final_dir);
                return Err(io(&self.partial_dir)(e));
            }
            self.committed = true;
            sync_dir(&parent)?;
            fault_point("new");
            if std::env::var_os(FAULT_ABORT_IN_SWAP).is_some_and(|v| v == "remove") {
                if let Some(e) = std::fs::read_dir(&old).map_err(io(&old))?.flatten().next() {
                    let _ = std::fs::remove_file(e.path());
                }
                fault_point("remove");
            }
            std::fs::remove_dir_all(&old).map_err(io(&old))?;
            sync_dir(&parent)?;
        } else {
            std::fs::rename(&self.partial_dir, &self.final_dir).map_err(io(&self.partial_dir))?;
            self.committed = true;
            sync_dir(&parent)?;
        }
        Ok(self.final_dir.clone())
    }
}

impl Drop for StageDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.partial_dir);
        }
        // The folder is gone (swapped in or removed): now the lock file may go.
        if self.owner.take().is_some() {
            let _ = std::fs::remove_file(owner_lock_path(&self.partial_dir));
        }
    }
}

/// Every file under `dir` (sub-folders included, e.g. a report's `figures/`), as its path
/// relative to `dir` with `/` separators and its size in bytes, sorted by path.
pub(super) fn files_under(dir: &Path) -> Result<Vec<(String, u64)>, OutputError> {
    fn walk(dir: &Path, prefix: &str, out: &mut Vec<(String, u64)>) -> Result<(), OutputError> {
        for e in std::fs::read_dir(dir).map_err(io(dir))?.flatten() {
            let name = format!("{prefix}{}", e.file_name().to_string_lossy());
            let p = e.path();
            let meta = std::fs::metadata(&p).map_err(io(&p))?;
            if meta.is_dir() {
                walk(&p, &format!("{name}/"), out)?;
            } else {
                out.push((name, meta.len()));
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, "", &mut out)?;
    out.sort();
    Ok(out)
}

/// Refuses a folder unless fovea's manifest accounts for every file in it (and in its
/// sub-folders: a merged sharded stage lists `shard=K/<file>`, a report `figures/<file>`).
fn check_owned(dir: &Path) -> Result<(), OutputError> {
    let listed: Vec<String> = match Manifest::read(dir) {
        Ok(m) => m.files.into_iter().map(|(n, _)| n).collect(),
        Err(OutputError::BadManifest { message, .. }) => {
            return Err(OutputError::UnreadableManifest {
                path: dir.to_path_buf(),
                message,
            })
        }
        Err(_) => Vec::new(),
    };
    let listed: Vec<&str> = listed.iter().map(String::as_str).collect();
    let foreign = unlisted_files(dir, &listed)?;
    if foreign.is_empty() {
        Ok(())
    } else {
        Err(OutputError::Foreign {
            path: dir.to_path_buf(),
            files: foreign.join(", "),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn manifest() -> Manifest {
        Manifest {
            pipeline: "p".into(),
            stage: "s".into(),
            kind: crate::pipeline::StageKind::Simulate,
            config_hash: "h".into(),
            stage_hash: "h".into(),
            fovea_version: "0".into(),
            files: vec![],
            rows: 0,
            wall_s: 0.0,
            key: None,
            hashes: BTreeMap::new(),
            peak_rss_bytes: None,
            shard: None,
            linked_from: None,
            train: Default::default(),
        }
    }

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("fovea-output-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn uncommitted_output_leaves_nothing_and_commit_replaces_own_output() {
        let root = tmp("commit");
        {
            let d = super::super::Outputs::new(&root, "p")
                .begin_stage("s", None, false)
                .unwrap();
            std::fs::write(d.file("a.parquet").unwrap(), b"x").unwrap();
            // dropped without commit
        }
        assert!(!root.join("datasets/p/s").exists());
        assert_eq!(
            std::fs::read_dir(root.join("datasets/p")).unwrap().count(),
            0
        );
        let d = super::super::Outputs::new(&root, "p")
            .begin_stage("s", None, false)
            .unwrap();
        std::fs::write(d.file("a.parquet").unwrap(), b"one").unwrap();
        let out = d.commit(manifest()).unwrap();
        assert_eq!(
            Manifest::read(&out).unwrap().files,
            vec![("a.parquet".to_string(), 3)]
        );
        // A second run replaces fovea's own output.
        let d = super::super::Outputs::new(&root, "p")
            .begin_stage("s", None, false)
            .unwrap();
        std::fs::write(d.file("b.parquet").unwrap(), b"two").unwrap();
        d.commit(manifest()).unwrap();
        assert!(!out.join("a.parquet").exists() && out.join("b.parquet").exists());
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn sub_folders_are_listed_and_guarded_file_by_file() {
        let root = tmp("nested");
        let parent = root.join("reports");
        let d = StageDir::begin_in(&parent, "p", false).unwrap();
        std::fs::create_dir_all(d.partial().join("figures")).unwrap();
        std::fs::write(d.partial().join("figures/a.png"), b"png").unwrap();
        std::fs::write(d.file("report.md").unwrap(), b"md").unwrap();
        let out = d.commit(manifest()).unwrap();
        assert_eq!(out, parent.join("p"));
        assert_eq!(
            Manifest::read(&out).unwrap().files,
            vec![
                ("figures/a.png".to_string(), 3),
                ("report.md".to_string(), 2)
            ]
        );
        // fovea's own folder is replaced; a user's file inside figures/ is not clobbered.
        StageDir::begin_in(&parent, "p", false).unwrap();
        std::fs::write(out.join("figures/mine.png"), b"user").unwrap();
        let err = StageDir::begin_in(&parent, "p", false).err().unwrap();
        assert!(err.to_string().contains("figures/mine.png"), "{err}");
        let _ = std::fs::remove_dir_all(&root);
    }

    /// Commits `<parent>/s` holding one file `a.parquet` with `bytes`.
    fn commit_s(parent: &Path, bytes: &[u8]) -> PathBuf {
        let d = StageDir::begin_in(parent, "s", false).unwrap();
        std::fs::write(d.file("a.parquet").unwrap(), bytes).unwrap();
        d.commit(manifest()).unwrap()
    }

    /// A finished partial folder as a commit leaves it just before its renames.
    fn finished_partial(parent: &Path, pid: u32, bytes: &[u8]) -> PathBuf {
        let d = StageDir::begin_in(parent, "t", true).unwrap();
        std::fs::write(d.file("a.parquet").unwrap(), bytes).unwrap();
        let out = d.commit(manifest()).unwrap();
        let partial = parent.join(format!(".s.partial-{pid}"));
        std::fs::rename(&out, &partial).unwrap();
        partial
    }

    #[test]
    fn a_stale_old_folder_does_not_block_the_next_commit() {
        // A kill after the new folder was swapped in, before the old one was removed.
        let parent = tmp("stale-old").join("datasets/p");
        let out = commit_s(&parent, b"one");
        std::fs::create_dir_all(parent.join(".s.old")).unwrap();
        std::fs::write(parent.join(".s.old/a.parquet"), b"zero").unwrap();
        let out2 = commit_s(&parent, b"two");
        assert_eq!(out2, out);
        assert_eq!(std::fs::read(out.join("a.parquet")).unwrap(), b"two");
        assert!(!parent.join(".s.old").exists());
        let _ = std::fs::remove_dir_all(parent.parent().unwrap().parent().unwrap());
    }

    #[test]
    fn an_interrupted_swap_is_rolled_forward_or_back() {
        let parent = tmp("recover").join("datasets/p");
        // Killed between the renames: the previous folder is aside, the new one finished.
        commit_s(&parent, b"one");
        let partial = finished_partial(&parent, 7, b"two");
        std::fs::rename(parent.join("s"), parent.join(".s.old")).unwrap();
        std::fs::create_dir_all(parent.join(".s.partial-8")).unwrap();
        assert_eq!(recover(&parent, "s").unwrap(), Recovery::RolledForward);
        assert_eq!(std::fs::read(parent.join("s/a.parquet")).unwrap(), b"two");
        assert!(!partial.exists() && !parent.join(".s.old").exists());
        assert!(!parent.join(".s.partial-8").exists(), "dead partials go");

        // The same, but the new folder's file was lost (no fsync, power cut): put the old back.
        let partial = finished_partial(&parent, 9, b"three");
        std::fs::write(partial.join("a.parquet"), b"thr").unwrap();
        std::fs::rename(parent.join("s"), parent.join(".s.old")).unwrap();
        assert_eq!(recover(&parent, "s").unwrap(), Recovery::RolledBack);
        assert_eq!(std::fs::read(parent.join("s/a.parquet")).unwrap(), b"two");
        assert!(!partial.exists() && !parent.join(".s.old").exists());

        // Killed during the old folder's removal.
        std::fs::create_dir_all(parent.join(".s.old")).unwrap();
        assert_eq!(recover(&parent, "s").unwrap(), Recovery::RemovedStale);
        assert_eq!(recover(&parent, "s").unwrap(), Recovery::Clean);
        let _ = std::fs::remove_dir_all(parent.parent().unwrap().parent().unwrap());
    }

    #[test]
    fn partial_names_carry_host_pid_and_nonce_and_a_live_writers_folder_is_left_alone() {
        let root = tmp("live");
        let parent = root.join("datasets/p");
        let first = StageDir::begin_in(&parent, "s", false).unwrap();
        let second = StageDir::begin_in(&parent, "s", false).unwrap();
        let name = first
            .partial()
            .file_name()
            .unwrap()
            .to_string_lossy()
            .into_owned();
        let tag = name.strip_prefix(".s.partial-").unwrap();
        assert!(tag.contains(&format!("-{}-", std::process::id())), "{name}");
        assert_ne!(first.partial(), second.partial());
        // The second begin_in recovered the folder: the first writer's partial survived it.
        assert!(first.partial().is_dir() && second.partial().is_dir());
        assert_eq!(recover(&parent, "s").unwrap(), Recovery::Clean);
        assert!(first.partial().is_dir(), "its writer holds the lock");
        let (a, b) = (
            first.partial().to_path_buf(),
            second.partial().to_path_buf(),
        );
        drop(first);
        assert!(!a.exists() && !owner_lock_path(&a).exists());
        assert!(b.is_dir());
        second.commit(manifest()).unwrap();
        assert!(!owner_lock_path(&b).exists());
        let left: Vec<String> = std::fs::read_dir(&parent)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(left, vec!["s".to_string()]);
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_dead_writers_partial_folder_and_its_lock_file_are_removed() {
        let root = tmp("dead");
        let parent = root.join("datasets/p");
        // Another pod's writer, with this pid, killed: its lock file is there but unlocked.
        let theirs = parent.join(format!(
            ".s.partial-pod-b-{}-00000000000000ff",
            std::process::id()
        ));
        std::fs::create_dir_all(&theirs).unwrap();
        std::fs::write(theirs.join("a.parquet"), b"half").unwrap();
        std::fs::write(owner_lock_path(&theirs), b"").unwrap();
        // And a lock file a writer killed between its two removals left behind.
        let orphan = owner_lock_path(&parent.join(".s.partial-pod-c-1-0000000000000001"));
        std::fs::write(&orphan, b"").unwrap();
        assert_eq!(recover(&parent, "s").unwrap(), Recovery::Clean);
        assert!(!theirs.exists() && !owner_lock_path(&theirs).exists());
        assert!(!orphan.exists());
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_commit_makes_every_file_and_name_durable_before_and_after_the_swap() {
        use crate::dataset::atomic::SYNCED;
        let root = tmp("durable");
        let parent = root.join("reports");
        StageDir::begin_in(&parent, "p", false)
            .unwrap()
            .commit(manifest())
            .unwrap();
        // Files written by code that does not sync them (the report's pages and figures).
        let d = StageDir::begin_in(&parent, "p", false).unwrap();
        let partial = d.partial().to_path_buf();
        std::fs::create_dir_all(partial.join("figures")).unwrap();
        std::fs::write(partial.join("figures/a.png"), b"png").unwrap();
        std::fs::write(partial.join("report.md"), b"md").unwrap();
        SYNCED.with(|s| s.borrow_mut().clear());
        d.commit(manifest()).unwrap();
        let synced = SYNCED.with(|s| s.borrow().clone());
        let at = |p: &Path| synced.iter().position(|s| s == p);
        let manifest_temp = synced
            .iter()
            .find(|p| {
                p.parent() == Some(partial.as_path())
                    && p.to_string_lossy().contains(&format!("{MANIFEST}.tmp-"))
            })
            .unwrap()
            .clone();
        let data = [
            partial.join("figures/a.png"),
            partial.join("report.md"),
            partial.join("figures"),
        ];
        for p in &data {
            assert!(
                at(p) < at(&manifest_temp) && at(p).is_some(),
                "{} synced before the manifest: {synced:?}",
                p.display()
            );
        }
        // The manifest's own rename, then each of the swap's two renames and the removal.
        let after = &synced[at(&manifest_temp).unwrap()..];
        assert_eq!(
            after.iter().filter(|p| **p == partial).count(),
            1,
            "{synced:?}"
        );
        assert_eq!(
            after.iter().filter(|p| **p == parent).count(),
            3,
            "{synced:?}"
        );
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn refuses_to_replace_a_folder_with_user_files() {
        let root = tmp("foreign");
        std::fs::create_dir_all(root.join("datasets/p/s")).unwrap();
        std::fs::write(root.join("datasets/p/s/notes.txt"), b"mine").unwrap();
        let err = super::super::Outputs::new(&root, "p")
            .begin_stage("s", None, false)
            .err()
            .unwrap();
        assert!(err.to_string().contains("notes.txt"), "{err}");
        assert!(root.join("datasets/p/s/notes.txt").exists());
        let _ = std::fs::remove_dir_all(&root);
    }
}
