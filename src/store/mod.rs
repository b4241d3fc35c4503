//! fovea's output store: where every output lives under an output root, and how a stage's
//! outputs are committed so that a crash never leaves a half-written folder that looks finished.
//!
//! * [`Outputs`]: the one type that joins output paths: `<root>/datasets/<pipeline>/<stage>`
//!   (with `shard=K/` partitions), `<root>/reports/<pipeline>/`, checkpoints beside the stage
//!   folders, the hash cache. No other module joins these by hand.
//! * [`StageDir`]: a stage folder being written: a hidden partial folder, committed with its
//!   manifest by one swap.
//! * [`Manifest`]: what a finished folder holds (files, sizes, BLAKE3, key, provenance).
//! * [`Shard`]: the `--shard K/N` slice of a dataset stage's episodes.
//! * [`ledger`]: the test ledger, every opening of a pipeline's sealed test.
//!
//! The store knows stage kinds only through [`StageKind`]; it runs nothing.

pub(crate) mod ledger;
mod manifest;
mod shard;
mod stage_dir;

pub(crate) use manifest::{hash_file, ShardInfo, MANIFEST};
pub use manifest::{Manifest, TrainRecord};
pub use shard::Shard;
pub use stage_dir::FAULT_ABORT_IN_SWAP;
pub(crate) use stage_dir::{Recovery, StageDir};

use crate::pipeline::StageKind;
use std::path::{Component, Path, PathBuf};

/// Errors about output locations.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: holds files fovea did not write ({files}); move them away or pass --force")]
    Foreign { path: PathBuf, files: String },
    #[error("{name:?}: not a plain file or folder name inside the output root")]
    Escapes { name: String },
    #[error("{path}: manifest is not valid: {message}")]
    BadManifest { path: PathBuf, message: String },
    #[error("{path}: its manifest cannot be read ({message}), so fovea cannot tell the files it wrote from others; move the folder away or pass --force")]
    UnreadableManifest { path: PathBuf, message: String },
    #[error("{path}: line {line} is not a test opening: {message}")]
    BadLedger {
        path: PathBuf,
        line: usize,
        message: String,
    },
    /// Writing a file atomically or syncing a file or folder to disk failed (the message names
    /// it).
    #[error(transparent)]
    File(#[from] crate::dataset::DatasetError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> OutputError + '_ {
    move |source| OutputError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Checks that `name` is one plain path component (no separators, `..`, or root).
pub(crate) fn plain_name(name: &str) -> Result<&str, OutputError> {
    let mut comps = Path::new(name).components();
    match (comps.next(), comps.next()) {
        (Some(Component::Normal(c)), None) if c == name && !name.starts_with('.') => Ok(name),
        _ => Err(OutputError::Escapes {
            name: name.to_string(),
        }),
    }
}

/// The files that hold `<stage_dir>/<file>` (a split, such as `train.parquet`), exactly as the
/// stage folder's manifest lists them: that file, or, for a merged sharded stage, the
/// `shard=K/<file>` files, in shard order (shards are consecutive episode slices, so rows stay
/// in episode order). Nothing the manifest does not list is ever read: a file copied into the
/// folder, or a shard folder of a stray `--shard` run, is not part of the stage (and the engine
/// takes the stage to be modified, `unlisted_files`). The files' hashes are the engine's to
/// check: it verifies every recorded file of a stage before a stage that reads it runs. Empty
/// when the stage has no such file, or the folder no manifest (not a finished stage).
pub fn split_files(stage_dir: &Path, file: &str) -> Result<Vec<PathBuf>, OutputError> {
    let file = plain_name(file)?;
    let Some(m) = manifest_if_any(stage_dir)? else {
        return Ok(Vec::new());
    };
    if m.files.iter().any(|(name, _)| name == file) {
        return Ok(vec![stage_dir.join(file)]);
    }
    let mut shards: Vec<(u32, PathBuf)> = m
        .files
        .iter()
        .filter_map(|(name, _)| {
            let (k, rest) = in_shard(name)?;
            (rest == file).then(|| (k, stage_dir.join(name)))
        })
        .collect();
    shards.sort();
    Ok(shards.into_iter().map(|(_, p)| p).collect())
}

/// The manifest of `dir`, `None` when it has none (not a folder fovea wrote).
fn manifest_if_any(dir: &Path) -> Result<Option<Manifest>, OutputError> {
    match Manifest::read(dir) {
        Ok(m) => Ok(Some(m)),
        Err(OutputError::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
            Ok(None)
        }
        Err(e) => Err(e),
    }
}

/// What `fovea inspect` found of a stage folder's files against its manifest.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Integrity {
    /// Listed files whose size and BLAKE3 are the recorded ones.
    pub intact: usize,
    /// Each listed file that is missing, of another size or other bytes, with what differs.
    pub damaged: Vec<String>,
}

/// Checks every file `dir`'s manifest lists against the size and BLAKE3 it recorded (hashing
/// each file); None for a folder without a manifest.
pub fn verify(dir: &Path) -> Result<Option<Integrity>, OutputError> {
    if !dir.is_dir() {
        return Ok(None);
    }
    let Some(m) = manifest_if_any(dir)? else {
        return Ok(None);
    };
    let mut out = Integrity {
        intact: 0,
        damaged: Vec::new(),
    };
    for (name, bytes) in &m.files {
        let relative = Path::new(name);
        if !relative
            .components()
            .all(|c| matches!(c, Component::Normal(_)))
        {
            return Err(OutputError::Escapes { name: name.clone() });
        }
        let path = dir.join(relative);
        let size = match std::fs::metadata(&path) {
            Ok(meta) => meta.len(),
            Err(e) => {
                out.damaged.push(format!("{name}: {e}"));
                continue;
            }
        };
        if size != *bytes {
            out.damaged.push(format!(
                "{name}: {size} bytes, the manifest recorded {bytes}"
            ));
            continue;
        }
        match m.hashes.get(name) {
            Some(recorded) if *recorded != hash_file(&path)? => out.damaged.push(format!(
                "{name}: its BLAKE3 is not the one the manifest recorded"
            )),
            Some(_) => out.intact += 1,
            None => out
                .damaged
                .push(format!("{name}: the manifest records no BLAKE3")),
        }
    }
    Ok(Some(out))
}

/// A manifest-listed name `shard=K/<file>` as `(K, <file>)`; `None` for any other name.
fn in_shard(name: &str) -> Option<(u32, &str)> {
    let (dir, rest) = name.split_once('/')?;
    Some((dir.strip_prefix("shard=")?.parse().ok()?, rest))
}

/// The `.parquet` files of the stage folder `dir` as its manifest lists them, for `fovea
/// inspect`: its own files, or a merged sharded stage's `shard=K/*.parquet`, in shard order
/// then by name. Empty when `dir` has no manifest (a file, or a folder fovea did not write).
pub fn dataset_files(dir: &Path) -> Result<Vec<PathBuf>, OutputError> {
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let Some(m) = manifest_if_any(dir)? else {
        return Ok(Vec::new());
    };
    let mut files: Vec<(u32, &str)> = m
        .files
        .iter()
        .filter(|(name, _)| name.ends_with(".parquet"))
        .filter_map(|(name, _)| {
            if !name.contains('/') {
                return Some((0, name.as_str()));
            }
            let (k, rest) = in_shard(name)?;
            (!rest.contains('/')).then_some((k, name.as_str()))
        })
        .collect();
    files.sort();
    Ok(files.into_iter().map(|(_, n)| dir.join(n)).collect())
}

/// The files under the stage folder `dir` (sub-folders included, as `/`-separated paths
/// relative to it) that `listed` does not account for: what fovea did not write there, or wrote
/// for another run (a `--shard` run's folder added after `fovea merge` recorded the stage).
/// Besides the listed files a stage folder holds only its manifest, each listed shard folder's
/// own manifest, and the hidden folders of a shard's swap (partial folders with their lock
/// files, a parked `.shard=K.old`).
/// A shard folder nothing in it is listed from is named as the folder (`shard=3`).
pub(crate) fn unlisted_files(dir: &Path, listed: &[&str]) -> Result<Vec<String>, OutputError> {
    let shard_dirs: Vec<&str> = listed
        .iter()
        .filter_map(|f| f.split_once('/').map(|(d, _)| d))
        .filter(|d| d.starts_with("shard="))
        .collect();
    let mut out = Vec::new();
    for (name, _) in stage_dir::files_under(dir)? {
        let (top, rest) = name.split_once('/').unwrap_or((name.as_str(), ""));
        // A shard's folder swap in progress, or the one a kill interrupted (`StageDir`).
        let partial = top.starts_with('.') && (top.contains(".partial-") || top.ends_with(".old"));
        let shard_manifest = rest == MANIFEST && shard_dirs.contains(&top);
        if name == MANIFEST || partial || shard_manifest || listed.contains(&name.as_str()) {
            continue;
        }
        // A whole shard folder nothing lists is named as the folder.
        let stray_shard =
            !rest.is_empty() && top.starts_with("shard=") && !shard_dirs.contains(&top);
        let item = if stray_shard {
            top.to_string()
        } else {
            name.clone()
        };
        if out.last() != Some(&item) {
            out.push(item);
        }
    }
    Ok(out)
}

/// Every path fovea reads or writes for one pipeline under one output root (`--out`, default the
/// working directory).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Outputs {
    root: PathBuf,
    pipeline: String,
}

impl Outputs {
    /// The outputs of pipeline `pipeline` under `root`. The pipeline's name was checked to be a
    /// plain name when the pipeline was loaded; the folders that write re-check it.
    pub fn new(root: &Path, pipeline: &str) -> Outputs {
        Outputs {
            root: root.to_path_buf(),
            pipeline: pipeline.to_string(),
        }
    }

    /// `<root>/datasets/<pipeline>/`: every dataset stage's folder, and their checkpoints.
    pub(crate) fn datasets(&self) -> PathBuf {
        self.root.join("datasets").join(&self.pipeline)
    }

    /// `<root>/datasets/<pipeline>/<stage>/`.
    pub(crate) fn stage(&self, stage: &str) -> PathBuf {
        self.datasets().join(stage)
    }

    /// A stage's folder in a run that is one shard (`<stage>/shard=K/`), or the stage's folder.
    pub(crate) fn stage_or_shard(&self, stage: &str, shard: Option<Shard>) -> PathBuf {
        match shard {
            Some(s) => self.stage(stage).join(s.dir_name()),
            None => self.stage(stage),
        }
    }

    /// `<root>/reports/<pipeline>/`: the report stage's folder, written as one unit.
    pub(crate) fn report(&self) -> PathBuf {
        self.root.join("reports").join(&self.pipeline)
    }

    /// Where a stage of `kind` keeps its outputs: the report folder for a report stage, else
    /// its dataset folder (this shard's, in a sharded run).
    pub(crate) fn of_kind(&self, stage: &str, kind: StageKind, shard: Option<Shard>) -> PathBuf {
        match kind {
            StageKind::Report => self.report(),
            _ => self.stage_or_shard(stage, shard),
        }
    }

    /// Every folder a stage of this pipeline may have written to, report folder included, for
    /// tools that look a stage up by name (the sweep table).
    pub(crate) fn candidates(&self, stage: &str) -> [PathBuf; 2] {
        [
            self.stage(stage),
            self.root.join("reports").join(&self.pipeline).join(stage),
        ]
    }

    /// The pipeline's test ledger (`store::ledger`):
    /// `<root>/datasets/<pipeline>.test-openings.jsonl`.
    pub(crate) fn test_ledger(&self) -> PathBuf {
        self.root
            .join("datasets")
            .join(format!("{}.test-openings.jsonl", self.pipeline))
    }

    /// `<root>/sweeps/<pipeline>/`: what a `matrix:` sweep writes about all its variants,
    /// apart from the pipeline's own report folder (which a run of the same pipeline without
    /// a matrix owns, and would otherwise find holding files it did not write).
    pub fn sweep(&self) -> PathBuf {
        self.root.join("sweeps").join(&self.pipeline)
    }

    /// A sweep's comparison table (`sweeps/<pipeline>/matrix.csv`).
    pub fn matrix_table(&self) -> PathBuf {
        self.sweep().join("matrix.csv")
    }

    /// The folder of a `training_seed` sweep's aggregate (`sweeps/<pipeline>/seeds/`:
    /// `seeds.json`, `seeds.md`, `figures/`).
    pub fn seeds_summary(&self) -> PathBuf {
        self.sweep().join("seeds")
    }

    /// The machine-local hash cache of one pipeline's files
    /// (`<root>/.fovea-cache/hashes-<pipeline>.json`; `hashes.json` for files of none), one
    /// file per pipeline so that pipelines sharing a root never overwrite each other's.
    pub(crate) fn hash_cache(root: &Path, pipeline: Option<&str>) -> PathBuf {
        let name = match pipeline {
            Some(p) => format!("hashes-{p}.json"),
            None => "hashes.json".to_string(),
        };
        root.join(".fovea-cache").join(name)
    }

    /// Starts writing a dataset stage's folder (this shard's, in a sharded run).
    pub(crate) fn begin_stage(
        &self,
        stage: &str,
        shard: Option<Shard>,
        force: bool,
    ) -> Result<StageDir, OutputError> {
        let parent = self.root.join("datasets").join(plain_name(&self.pipeline)?);
        match shard {
            None => StageDir::begin_in(&parent, stage, force),
            Some(s) => {
                StageDir::begin_shard(&parent.join(plain_name(stage)?), &s.dir_name(), force)
            }
        }
    }

    /// Finishes or undoes an interrupted folder swap of a stage of `kind` (this shard's folder,
    /// in a sharded run), so that the engine sees the stage as the last commit left it. Call it
    /// under the pipeline's run lock, before deciding what runs.
    pub(crate) fn recover(
        &self,
        stage: &str,
        kind: StageKind,
        shard: Option<Shard>,
    ) -> Result<Recovery, OutputError> {
        if kind == StageKind::Report {
            return stage_dir::recover(&self.root.join("reports"), plain_name(&self.pipeline)?);
        }
        let parent = self.root.join("datasets").join(plain_name(&self.pipeline)?);
        match shard {
            None => stage_dir::recover(&parent, stage),
            Some(s) => stage_dir::recover(&parent.join(plain_name(stage)?), &s.dir_name()),
        }
    }

    /// Starts writing the report folder `reports/<pipeline>/`.
    pub(crate) fn begin_report(&self, force: bool) -> Result<StageDir, OutputError> {
        StageDir::begin_in(&self.root.join("reports"), &self.pipeline, force)
    }

    /// Starts writing the folder of a stage of `kind` (report or dataset, unsharded).
    pub(crate) fn begin_of_kind(
        &self,
        stage: &str,
        kind: StageKind,
        force: bool,
    ) -> Result<StageDir, OutputError> {
        match kind {
            StageKind::Report => self.begin_report(force),
            _ => self.begin_stage(stage, None, force),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_cannot_escape_the_root() {
        assert!(plain_name("render").is_ok());
        for bad in ["../x", "a/b", "/etc", "..", ".hidden", ""] {
            assert!(plain_name(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn paths_follow_the_layout() {
        let o = Outputs::new(Path::new("/out"), "quick");
        assert_eq!(o.stage("render"), Path::new("/out/datasets/quick/render"));
        let s = Shard { index: 2, count: 4 };
        assert_eq!(
            o.stage_or_shard("render", Some(s)),
            Path::new("/out/datasets/quick/render/shard=2")
        );
        assert_eq!(o.report(), Path::new("/out/reports/quick"));
        assert_eq!(
            o.of_kind("report", StageKind::Report, Some(s)),
            Path::new("/out/reports/quick")
        );
    }
}
