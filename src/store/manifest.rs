//! The manifest of a finished stage folder (`fovea-stage.json`): every file with its size and
//! BLAKE3, the stage's key and provenance. A folder is fovea's only if its manifest lists every
//! file in it.

use super::OutputError;
use crate::nn::Precision;
use crate::pipeline::StageKind;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Name of the manifest every finished stage folder holds.
pub(crate) const MANIFEST: &str = "fovea-stage.json";

/// What a finished stage folder contains.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub pipeline: String,
    pub stage: String,
    pub kind: StageKind,
    pub config_hash: String,
    pub stage_hash: String,
    pub fovea_version: String,
    /// Files of the stage, relative to its folder, with their sizes in bytes.
    pub files: Vec<(String, u64)>,
    /// Rows written, all files together.
    pub rows: u64,
    /// Wall time of the stage, s.
    pub wall_s: f64,
    /// The engine's cache key of the run that wrote this folder (`engine::key`): lets a run that
    /// was killed between committing this folder and updating the lock file recognise the
    /// folder as finished.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
    /// Hex BLAKE3 of each file in `files`, by name (filled in at commit).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub hashes: BTreeMap<String, String>,
    /// Peak resident memory of the fovea process while this stage ran, bytes (Linux `VmHWM`,
    /// reset when the stage started). With stages running in parallel it is the whole
    /// process's peak over that time, shared with the stages running alongside.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub peak_rss_bytes: Option<u64>,
    /// Which slice of the episodes this folder holds, for a sharded run (`--shard K/N`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<ShardInfo>,
    /// In a sweep, a stage whose key equals another variant's is not made again: its files are
    /// hard links to (or copies of) that stage's, named here relative to the output root. Its
    /// files' metadata then names the variant that made them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub linked_from: Option<String>,
    /// What only a train stage records (empty for every other kind); its keys sit at the top
    /// level of the JSON, as they always have.
    #[serde(flatten, default)]
    pub train: TrainRecord,
}

/// What a train stage's manifest adds: how the stage trained, as the evaluate stage and the
/// report need it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainRecord {
    /// The network's precision as it ran (`auto` resolved; written `fp32` or `bf16`): the
    /// evaluate stage runs the model in it, the report shows it. None for tabular.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub precision: Option<Precision>,
    /// The lost-marker penalty as it trained, mm (`auto` resolved): the report shows it. None
    /// for supervised.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lost_marker_penalty_mm: Option<f64>,
    /// A DQN train stage with `model_selection: best_val`: the training episodes done when its
    /// model's weights were taken, and their val accuracy. The report shows it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_after_episodes: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_val_accuracy: Option<f64>,
}

/// One shard of a stage: the `index`-th of `count` equal slices of the episodes, which are
/// `episodes[0]..episodes[1]` (half-open).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardInfo {
    pub index: u32,
    pub count: u32,
    pub episodes: [u32; 2],
}

impl Manifest {
    pub fn read(dir: &Path) -> Result<Manifest, OutputError> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(super::io(&path))?;
        serde_json::from_str(&text).map_err(|e| OutputError::BadManifest {
            path: path.clone(),
            message: e.to_string(),
        })
    }

    /// Writes the manifest into `dir` atomically (temporary name, synced, renamed, folder
    /// synced), so that after a power cut it is the old manifest or the new one, never empty.
    pub(crate) fn write(&self, dir: &Path) -> Result<(), OutputError> {
        let path = dir.join(MANIFEST);
        let text = serde_json::to_string_pretty(self).map_err(|e| OutputError::BadManifest {
            path: path.clone(),
            message: e.to_string(),
        })?;
        Ok(crate::dataset::atomic::write_file(&path, text.as_bytes())?)
    }
}

/// Hex BLAKE3 of a file's bytes, read in large blocks (memory stays bounded).
pub(crate) fn hash_file(path: &Path) -> Result<String, OutputError> {
    let mut hasher = blake3::Hasher::new();
    hasher
        .update_reader(std::fs::File::open(path).map_err(super::io(path))?)
        .map_err(super::io(path))?;
    Ok(hasher.finalize().to_hex().to_string())
}
