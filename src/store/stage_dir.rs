//! A stage folder while it is written, and how it avoids leaving half-written or clobbered
//! outputs.
//!
//! A stage writes every file into a hidden partial folder `datasets/<pipeline>/.<stage>.partial-<pid>`
//! and, when all are complete, writes its manifest (`fovea-stage.json`) and swaps the folder into
//! place. A crash or Ctrl-C therefore leaves at most a hidden partial folder (removed by the next
//! run), never a stage folder that looks finished. An existing stage folder is replaced only if
//! fovea made it (its manifest lists every file in it); anything else there is a user's data,
//! and the stage refuses to touch it unless asked to with `--force`.

use super::{hash_file, io, plain_name, Manifest, OutputError, MANIFEST};
use std::path::{Path, PathBuf};

/// The folder of one stage's outputs while it is being written.
pub(crate) struct StageDir {
    final_dir: PathBuf,
    partial_dir: PathBuf,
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
        if final_dir.exists() && !force {
            check_owned(&final_dir)?;
        }
        std::fs::create_dir_all(parent).map_err(io(parent))?;
        // Remove partial folders that crashed runs of this stage left behind.
        let prefix = format!(".{name}.partial-");
        if let Ok(entries) = std::fs::read_dir(parent) {
            for e in entries.flatten() {
                if e.file_name().to_string_lossy().starts_with(&prefix) {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        let partial_dir = parent.join(format!("{prefix}{}", std::process::id()));
        std::fs::create_dir_all(&partial_dir).map_err(io(&partial_dir))?;
        Ok(StageDir {
            final_dir,
            partial_dir,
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
        let mpath = self.partial_dir.join(MANIFEST);
        let text =
            serde_json::to_string_pretty(&manifest).map_err(|e| OutputError::BadManifest {
                path: mpath.clone(),
                message: e.to_string(),
            })?;
        std::fs::write(&mpath, text).map_err(io(&mpath))?;
        if self.final_dir.exists() {
            let old = self.partial_dir.with_extension("old");
            std::fs::rename(&self.final_dir, &old).map_err(io(&self.final_dir))?;
            std::fs::rename(&self.partial_dir, &self.final_dir).map_err(io(&self.partial_dir))?;
            std::fs::remove_dir_all(&old).map_err(io(&old))?;
        } else {
            std::fs::rename(&self.partial_dir, &self.final_dir).map_err(io(&self.partial_dir))?;
        }
        self.committed = true;
        Ok(self.final_dir.clone())
    }
}

impl Drop for StageDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.partial_dir);
        }
    }
}

/// Every file under `dir` (sub-folders included, e.g. a report's `figures/`), as its path
/// relative to `dir` with `/` separators and its size in bytes, sorted by path.
fn files_under(dir: &Path) -> Result<Vec<(String, u64)>, OutputError> {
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
/// sub-folders).
fn check_owned(dir: &Path) -> Result<(), OutputError> {
    // Paths relative to the folder, sub-folders included (a merged sharded stage lists
    // `shard=K/<file>`, a report `figures/<file>`).
    let listed: Vec<String> = match Manifest::read(dir) {
        Ok(m) => m.files.into_iter().map(|(n, _)| n).collect(),
        Err(_) => Vec::new(),
    };
    let mut foreign = Vec::new();
    for (n, _) in files_under(dir)? {
        let top = n.split('/').next().unwrap_or_default();
        // Hidden partial folders of shards being written (removed by their next run).
        let partial = top.starts_with('.') && top.contains(".partial-");
        if n != MANIFEST && !partial && !listed.contains(&n) {
            foreign.push(n);
        }
    }
    if foreign.is_empty() {
        Ok(())
    } else {
        foreign.sort();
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
            precision: None,
            lost_marker_penalty_mm: None,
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
