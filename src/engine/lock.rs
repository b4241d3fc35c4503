//! The lock file: what each stage was last made from and what it made, so that a later run can
//! tell an up-to-date stage from a stale one. It is YAML, sorted, free of timings and machine
//! paths, so that it diffs well and can be committed next to the pipeline
//! (`pipelines/quick.yaml` -> `pipelines/quick.lock.yaml`).

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Version of the lock file layout.
pub(crate) const LOCK_VERSION: u32 = 1;

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LockFile {
    pub version: u32,
    /// By pipeline name (a matrix variant's name for its variants), then by stage name.
    pub pipelines: BTreeMap<String, BTreeMap<String, LockEntry>>,
}

/// One stage as last made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LockEntry {
    pub kind: String,
    /// `engine::key::stage_key` of everything below.
    pub key: String,
    pub seed: u64,
    /// A train stage's training seed, where the pipeline sets one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training_seed: Option<u64>,
    pub fovea_version: String,
    /// The stage's resolved parameters (defaults filled in).
    pub params: serde_json::Value,
    /// Digest of each input stage's outputs it was made from.
    pub inputs: BTreeMap<String, String>,
    pub outputs: OutputRecord,
}

/// The record of a stage's files as the lock file keeps it: the folder (relative to the output
/// root) and each file in it with its size and hash. (Not `store::Outputs`, which says where
/// outputs go; this says what a made stage's folder held.)
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputRecord {
    pub dir: String,
    pub files: BTreeMap<String, FileRecord>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileRecord {
    pub bytes: u64,
    pub blake3: String,
}

/// A lock file that cannot be read or written.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path}: not a fovea lock file: {message} (move it away to start afresh)")]
    Bad { path: PathBuf, message: String },
}

/// The lock file of a pipeline file: `x.yaml` -> `x.lock.yaml`, beside it.
pub fn lock_path_for(pipeline_file: &Path) -> PathBuf {
    let stem = pipeline_file
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "pipeline".into());
    pipeline_file.with_file_name(format!("{stem}.lock.yaml"))
}

impl OutputRecord {
    /// One digest of all the files (names and contents): what a consumer's key includes.
    pub(crate) fn digest(&self) -> String {
        let mut h = blake3::Hasher::new();
        h.update(b"fovea.outputs.v1\n");
        for (name, f) in &self.files {
            h.update(name.as_bytes());
            h.update(b"\0");
            h.update(f.blake3.as_bytes());
            h.update(b"\n");
        }
        h.finalize().to_hex().to_string()
    }
}

impl LockFile {
    /// Reads `path`; a missing file is an empty lock.
    pub fn read(path: &Path) -> Result<LockFile, LockError> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok(LockFile {
                    version: LOCK_VERSION,
                    pipelines: BTreeMap::new(),
                })
            }
            Err(e) => {
                return Err(LockError::Io {
                    path: path.into(),
                    message: e.to_string(),
                })
            }
        };
        let lock: LockFile = serde_yaml::from_str(&text).map_err(|e| LockError::Bad {
            path: path.into(),
            message: e.to_string(),
        })?;
        if lock.version != LOCK_VERSION {
            return Err(LockError::Bad {
                path: path.into(),
                message: format!("version {}, expected {LOCK_VERSION}", lock.version),
            });
        }
        Ok(lock)
    }

    /// Writes the lock atomically (temporary name, then rename): a kill leaves the old or the
    /// new file, never half of one.
    pub(crate) fn write(&self, path: &Path) -> Result<(), LockError> {
        let body = serde_yaml::to_string(self).map_err(|e| LockError::Io {
            path: path.into(),
            message: e.to_string(),
        })?;
        let text = format!(
            "# Written by `fovea run`/`fovea merge`: what each stage was made from and made.\n\
             # Commit it with the pipeline; `fovea status` compares against it.\n{body}"
        );
        crate::dataset::atomic::write_file(path, text.as_bytes()).map_err(|e| LockError::Io {
            path: path.into(),
            message: e.to_string(),
        })
    }

    pub(crate) fn entry(&self, pipeline: &str, stage: &str) -> Option<&LockEntry> {
        self.pipelines.get(pipeline)?.get(stage)
    }

    pub(crate) fn set(&mut self, pipeline: &str, stage: &str, entry: LockEntry) {
        self.pipelines
            .entry(pipeline.to_string())
            .or_default()
            .insert(stage.to_string(), entry);
    }
}
