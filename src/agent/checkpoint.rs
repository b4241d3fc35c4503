//! Resumable DQN training checkpoints.
//!
//! A checkpoint holds everything the training loop's future depends on: the online and target
//! networks, Adam's moments and step count, the replay buffer (frames and order, so the next
//! mini-batches are the ones an uninterrupted run draws), the logs so far and the counters
//! (episodes done, environment steps, gradient steps). Every other random draw is derived from
//! the seed and one of those counters (exploration from the episode index, mini-batches and
//! dropout masks from the gradient-step index), so there is no RNG state to save beyond them:
//! a resumed run continues bit for bit where the interrupted one stopped.
//!
//! Layout: `datasets/<pipeline>/.<stage>.checkpoint-<episodes>/`, one folder per checkpoint.
//! The state file `checkpoint.json` is written last and lists every other file with its size
//! and BLAKE3 hash, so a folder without it (a crash while writing) or whose files do not match
//! it is never resumed from. Older checkpoints are removed only after a newer one is complete,
//! so some complete checkpoint survives a crash at any moment.

use super::log::TrainingLog;
use super::replay::ReplayBuffer;
use super::{Adam, NetConfig, QNet};
use crate::dataset::atomic::write_file;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Name of the state file that completes a checkpoint folder.
pub(crate) const STATE_FILE: &str = "checkpoint.json";
const ONLINE: &str = "online.safetensors";
const TARGET: &str = "target.safetensors";
const REPLAY: &str = "replay.bin";
const FORMAT: u32 = 1;

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub(crate) enum CheckpointError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("checkpoint {path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error(transparent)]
    Agent(#[from] super::AgentError),
    #[error(transparent)]
    Log(#[from] super::log::LogError),
    #[error(transparent)]
    Output(#[from] crate::dataset::DatasetError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Size (bytes) and BLAKE3 hash (hex) of a file, streamed.
fn hash_file(path: &Path) -> Result<(u64, String), CheckpointError> {
    let mut f = std::fs::File::open(path).map_err(io(path))?;
    let mut h = blake3::Hasher::new();
    let size = std::io::copy(&mut f, &mut h).map_err(io(path))?;
    Ok((size, h.finalize().to_hex().to_string()))
}

/// Where the training loop stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct Counters {
    /// Training episodes completed (the next one to play has this index).
    pub episodes_done: u32,
    /// Environment steps taken (transitions pushed), including offline pre-training ones only
    /// if they were counted by the loop (they are not: they enter the buffer directly).
    pub env_steps: u64,
    /// Gradient steps taken.
    pub grad_steps: u64,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct State {
    format: u32,
    /// What the checkpoint was made for: resumable only into a run with the same key.
    key: String,
    counters: Counters,
    /// Files of the folder with their sizes (bytes) and BLAKE3 hashes (hex).
    files: Vec<(String, u64, String)>,
}

/// Everything a resumed run continues from.
pub(crate) struct Resumed {
    pub counters: Counters,
    pub online: QNet,
    pub target: QNet,
    pub opt: Adam,
    pub replay: ReplayBuffer,
    pub log: TrainingLog,
    pub folder: PathBuf,
}

/// What looking for a checkpoint found.
pub(crate) enum Found {
    None,
    /// A complete checkpoint for another configuration (not resumed; removed by the caller's
    /// next save or by [`Checkpoints::clear`]).
    Stale {
        folder: PathBuf,
    },
    Resumable(Box<Resumed>),
}

/// The checkpoints of one train stage.
pub(crate) struct Checkpoints {
    parent: PathBuf,
    stage: String,
}

impl Checkpoints {
    /// Checkpoints of `stage`, kept beside its output folder in `parent`
    /// (`datasets/<pipeline>`).
    pub(crate) fn new(parent: &Path, stage: &str) -> Self {
        Checkpoints {
            parent: parent.to_path_buf(),
            stage: stage.to_string(),
        }
    }

    fn prefix(&self) -> String {
        format!(".{}.checkpoint-", self.stage)
    }

    /// Existing checkpoint folders, newest (most episodes) first.
    fn folders(&self) -> Result<Vec<(u32, PathBuf)>, CheckpointError> {
        let mut out = Vec::new();
        let entries = match std::fs::read_dir(&self.parent) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
            Err(e) => return Err(io(&self.parent)(e)),
        };
        let prefix = self.prefix();
        for e in entries {
            let e = e.map_err(io(&self.parent))?;
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(n) = name.strip_prefix(&prefix).and_then(|n| n.parse().ok()) {
                out.push((n, e.path()));
            }
        }
        out.sort_by_key(|f| std::cmp::Reverse(f.0));
        Ok(out)
    }

    /// Writes a complete checkpoint after `counters.episodes_done` episodes, then removes the
    /// older ones. Returns its folder.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn save(
        &self,
        key: &str,
        counters: Counters,
        online: &QNet,
        target: &QNet,
        opt: &Adam,
        replay: &ReplayBuffer,
        log: &TrainingLog,
    ) -> Result<PathBuf, CheckpointError> {
        let folder = self
            .parent
            .join(format!("{}{:08}", self.prefix(), counters.episodes_done));
        if folder.exists() {
            std::fs::remove_dir_all(&folder).map_err(io(&folder))?;
        }
        std::fs::create_dir_all(&folder).map_err(io(&folder))?;
        online.save(&folder.join(ONLINE), Some(opt))?;
        target.save(&folder.join(TARGET), None)?;
        // Streamed, not built in memory: the paper preset's buffer is ~2.5 GB of frames.
        let replay_path = folder.join(REPLAY);
        let file = std::fs::File::create(&replay_path).map_err(io(&replay_path))?;
        let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
        replay.write_to(&mut w).map_err(io(&replay_path))?;
        let file = w
            .into_inner()
            .map_err(|e| io(&replay_path)(e.into_error()))?;
        file.sync_all().map_err(io(&replay_path))?;
        log.write(&folder)?;
        let mut files = Vec::new();
        let mut names: Vec<String> = std::fs::read_dir(&folder)
            .map_err(io(&folder))?
            .map(|e| e.map(|e| e.file_name().to_string_lossy().into_owned()))
            .collect::<Result<_, _>>()
            .map_err(io(&folder))?;
        names.sort();
        for n in names {
            let p = folder.join(&n);
            let (size, hash) = hash_file(&p)?;
            files.push((n, size, hash));
        }
        let state = State {
            format: FORMAT,
            key: key.to_string(),
            counters,
            files,
        };
        let json = serde_json::to_vec_pretty(&state).map_err(|e| CheckpointError::Invalid {
            path: folder.clone(),
            message: e.to_string(),
        })?;
        write_file(&folder.join(STATE_FILE), &json)?;
        for (n, old) in self.folders()? {
            if n != counters.episodes_done {
                std::fs::remove_dir_all(&old).map_err(io(&old))?;
            }
        }
        Ok(folder)
    }

    /// The newest complete checkpoint, loaded if its key is `key`. Incomplete folders (no state
    /// file: a crash while writing) are removed; a folder whose files do not match its state
    /// file is an error (something else changed it).
    pub(crate) fn find(
        &self,
        key: &str,
        net: &NetConfig,
        capacity: usize,
        resolution: u32,
    ) -> Result<Found, CheckpointError> {
        for (_, folder) in self.folders()? {
            let state_path = folder.join(STATE_FILE);
            let Ok(text) = std::fs::read(&state_path) else {
                std::fs::remove_dir_all(&folder).map_err(io(&folder))?;
                continue;
            };
            let invalid = |message: String| CheckpointError::Invalid {
                path: folder.clone(),
                message,
            };
            let state: State = serde_json::from_slice(&text).map_err(|e| invalid(e.to_string()))?;
            if state.format != FORMAT || state.key != key {
                return Ok(Found::Stale { folder });
            }
            for (name, size, hash) in &state.files {
                let p = folder.join(name);
                if hash_file(&p)? != (*size, hash.clone()) {
                    return Err(invalid(format!("{name} does not match {STATE_FILE}")));
                }
            }
            let (online, opt) = QNet::load(net.clone(), &folder.join(ONLINE))?;
            let opt = opt.ok_or_else(|| invalid(format!("{ONLINE} has no optimiser state")))?;
            let (target, _) = QNet::load(net.clone(), &folder.join(TARGET))?;
            let replay_path = folder.join(REPLAY);
            let file = std::fs::File::open(&replay_path).map_err(io(&replay_path))?;
            let mut r = std::io::BufReader::with_capacity(1 << 20, file);
            let replay = ReplayBuffer::read_from(&mut r, capacity, resolution)
                .map_err(|m| invalid(format!("{REPLAY}: {m}")))?;
            let log = TrainingLog::read(&folder)?;
            return Ok(Found::Resumable(Box::new(Resumed {
                counters: state.counters,
                online,
                target,
                opt,
                replay,
                log,
                folder,
            })));
        }
        Ok(Found::None)
    }

    /// Removes every checkpoint of the stage (after its output is committed, or when starting
    /// over).
    pub(crate) fn clear(&self) -> Result<(), CheckpointError> {
        for (_, f) in self.folders()? {
            std::fs::remove_dir_all(&f).map_err(io(&f))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::log::EpisodeRow;
    use crate::agent::replay::{Frame, Transition};
    use crate::agent::AdamConfig;
    use std::sync::Arc;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("fovea-ckpt-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn net() -> NetConfig {
        NetConfig {
            resolution: 8,
            channels: [2, 2, 2],
            dense: [4, 4],
            actions: 4,
            dropout: 0.0,
            precision: Default::default(),
        }
    }

    fn parts() -> (QNet, QNet, Adam, ReplayBuffer, TrainingLog) {
        let online = QNet::new(net(), 1).unwrap();
        let target = QNet::new(net(), 2).unwrap();
        let opt = online.adam(AdamConfig::default()).unwrap();
        let mut replay = ReplayBuffer::new(10, 8).unwrap();
        let mut s: Frame = Arc::from(vec![1u8; 192]);
        for i in 0..4u8 {
            let n: Frame = Arc::from(vec![i + 2; 192]);
            replay
                .push(Transition {
                    state: s,
                    action: i as usize % 4,
                    reward: -0.5 * i as f64,
                    next_state: n.clone(),
                    terminated: i == 3,
                })
                .unwrap();
            s = n;
        }
        let log = TrainingLog {
            episodes: vec![EpisodeRow {
                episode: 0,
                reward_sum: -2.0,
                length: 4,
                mean_loss: Some(0.5),
                epsilon: 1.0,
                mean_max_q: None,
                terminated: true,
                truncated: false,
            }],
            ..TrainingLog::default()
        };
        (online, target, opt, replay, log)
    }

    fn params(n: &QNet) -> Vec<Vec<f32>> {
        n.params()
            .iter()
            .map(|p| {
                p.as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            })
            .collect()
    }

    #[test]
    fn a_checkpoint_round_trips_and_only_the_newest_is_kept() {
        let dir = scratch("roundtrip");
        let c = Checkpoints::new(&dir, "dqn");
        let (online, target, opt, replay, log) = parts();
        let k = Counters {
            episodes_done: 5,
            env_steps: 40,
            grad_steps: 9,
        };
        c.save("key", k, &online, &target, &opt, &replay, &log)
            .unwrap();
        let k2 = Counters {
            episodes_done: 10,
            ..k
        };
        c.save("key", k2, &online, &target, &opt, &replay, &log)
            .unwrap();
        assert_eq!(c.folders().unwrap().len(), 1);
        let Found::Resumable(r) = c.find("key", &net(), 10, 8).unwrap() else {
            panic!("not resumable")
        };
        assert_eq!(r.counters, k2);
        assert_eq!(params(&r.online), params(&online));
        assert_eq!(params(&r.target), params(&target));
        assert_eq!(r.opt.steps(), opt.steps());
        assert_eq!(
            r.replay.iter().collect::<Vec<_>>(),
            replay.iter().collect::<Vec<_>>()
        );
        assert_eq!(r.log, log);
        // Another configuration's key is stale, never resumed.
        assert!(matches!(
            c.find("other", &net(), 10, 8).unwrap(),
            Found::Stale { .. }
        ));
        // A changed file is an error, not a silent resume.
        std::fs::write(r.folder.join("episodes.csv"), "x").unwrap();
        assert!(matches!(
            c.find("key", &net(), 10, 8),
            Err(CheckpointError::Invalid { .. })
        ));
        c.clear().unwrap();
        assert!(matches!(c.find("key", &net(), 10, 8).unwrap(), Found::None));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_incomplete_folder_is_ignored_and_removed() {
        let dir = scratch("incomplete");
        let c = Checkpoints::new(&dir, "dqn");
        let (online, target, opt, replay, log) = parts();
        let k = Counters {
            episodes_done: 4,
            env_steps: 1,
            grad_steps: 0,
        };
        c.save("key", k, &online, &target, &opt, &replay, &log)
            .unwrap();
        // A crash while writing a later checkpoint: its folder has no state file.
        let partial = dir.join(".dqn.checkpoint-00000008");
        std::fs::create_dir_all(&partial).unwrap();
        std::fs::write(partial.join(ONLINE), "half").unwrap();
        let Found::Resumable(r) = c.find("key", &net(), 10, 8).unwrap() else {
            panic!("the complete checkpoint should be found")
        };
        assert_eq!(r.counters, k);
        assert!(!partial.exists());
        // A checkpoint for another network shape is refused with the tensor named.
        let other = NetConfig {
            dense: [5, 4],
            ..net()
        };
        let err = c.find("key", &other, 10, 8).err().unwrap().to_string();
        assert!(err.contains("shape"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
