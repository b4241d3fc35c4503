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
//! it is never resumed from. Every file and the folder are synced before the state file is
//! written, and the state file before older checkpoints are removed, so some complete
//! checkpoint survives a crash or power cut at any moment.
//!
//! A complete checkpoint that cannot be used (its files do not match the state file, a network
//! or replay file does not load: disk corruption, a power cut on a file system that reorders
//! writes) must not stop training for good: it is set aside as
//! `.<stage>.unusable-checkpoint-<episodes>/` with a warning, and the next older one is tried,
//! else training starts afresh. [`Checkpoints::clear`] (a finished stage, `--force`) removes
//! set-aside folders too.

use super::log::TrainingLog;
use super::replay::ReplayBuffer;
use super::run_state::{BestMark, BestWeights, Counters, Resumed};
use super::{Adam, NetConfig, QNet};
use crate::dataset::atomic::{sync_dir, sync_file, write_file};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Name of the state file that completes a checkpoint folder.
pub(crate) const STATE_FILE: &str = "checkpoint.json";
const ONLINE: &str = "online.safetensors";
const TARGET: &str = "target.safetensors";
const REPLAY: &str = "replay.bin";
const BEST: &str = "best.safetensors";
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

/// [`hash_file`], and the file's data flushed to disk (the networks' writer does not sync).
fn hash_and_sync(path: &Path) -> Result<(u64, String), CheckpointError> {
    let hashed = hash_file(path)?;
    sync_file(path)?;
    Ok(hashed)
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
    /// `model_selection: best_val`: when the weights in `best.safetensors` were taken.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    best: Option<BestMark>,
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
        best: Option<&BestWeights>,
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
        if let Some(b) = best {
            b.net.save(&folder.join(BEST), None)?;
        }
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
            let (size, hash) = hash_and_sync(&p)?;
            files.push((n, size, hash));
        }
        sync_dir(&folder)?;
        let state = State {
            format: FORMAT,
            key: key.to_string(),
            counters,
            files,
            best: best.map(|b| b.mark),
        };
        let json = serde_json::to_vec_pretty(&state).map_err(|e| CheckpointError::Invalid {
            path: folder.clone(),
            message: e.to_string(),
        })?;
        write_file(&folder.join(STATE_FILE), &json)?;
        // The folder's own name, before the older checkpoints go.
        sync_dir(&self.parent)?;
        for (n, old) in self.folders()? {
            if n != counters.episodes_done {
                std::fs::remove_dir_all(&old).map_err(io(&old))?;
            }
        }
        Ok(folder)
    }

    /// Where an unusable checkpoint after `episodes` episodes is set aside.
    fn set_aside_path(&self, episodes: u32) -> PathBuf {
        self.parent
            .join(format!(".{}.unusable-checkpoint-{episodes:08}", self.stage))
    }

    /// Set-aside folders of this stage.
    fn set_aside_folders(&self) -> Result<Vec<PathBuf>, CheckpointError> {
        let prefix = format!(".{}.unusable-checkpoint-", self.stage);
        match std::fs::read_dir(&self.parent) {
            Ok(entries) => Ok(entries
                .flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
                .map(|e| e.path())
                .collect()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
            Err(e) => Err(io(&self.parent)(e)),
        }
    }

    /// The newest usable checkpoint, loaded if its key is `key`. Incomplete folders (no state
    /// file: a crash while writing) are removed; a complete one that cannot be used is set aside
    /// with a warning through `warn` and the next older one tried (see the module doc).
    pub(crate) fn find(
        &self,
        key: &str,
        net: &NetConfig,
        capacity: usize,
        resolution: u32,
        warn: &dyn Fn(&str),
    ) -> Result<Found, CheckpointError> {
        for (episodes, folder) in self.folders()? {
            let state_path = folder.join(STATE_FILE);
            let Ok(text) = std::fs::read(&state_path) else {
                // Its state file is written last: a checkpoint without one was cut short.
                std::fs::remove_dir_all(&folder).map_err(io(&folder))?;
                warn(&format!(
                    "checkpoint after {episodes} episodes was not finished (no {STATE_FILE}: \
                     the run was stopped while writing it); removed"
                ));
                continue;
            };
            match load(&folder, &text, key, net, capacity, resolution) {
                Ok(Some(resumed)) => return Ok(Found::Resumable(Box::new(resumed))),
                Ok(None) => return Ok(Found::Stale { folder }),
                Err(why) => {
                    let aside = self.set_aside_path(episodes);
                    if aside.exists() {
                        std::fs::remove_dir_all(&aside).map_err(io(&aside))?;
                    }
                    std::fs::rename(&folder, &aside).map_err(io(&folder))?;
                    sync_dir(&self.parent)?;
                    warn(&format!(
                        "warning: checkpoint after {episodes} episodes is unusable ({why}); set \
                         aside as {} (removed when the stage finishes)",
                        aside.display()
                    ));
                }
            }
        }
        Ok(Found::None)
    }

    /// Removes every checkpoint of the stage (after its output is committed, or when starting
    /// over).
    pub(crate) fn clear(&self) -> Result<(), CheckpointError> {
        for (_, f) in self.folders()? {
            std::fs::remove_dir_all(&f).map_err(io(&f))?;
        }
        for f in self.set_aside_folders()? {
            std::fs::remove_dir_all(&f).map_err(io(&f))?;
        }
        Ok(())
    }
}

/// Loads the complete checkpoint in `folder` whose state file reads `state_text`: None if it
/// was made for another key (or format), the reason if it cannot be used.
fn load(
    folder: &Path,
    state_text: &[u8],
    key: &str,
    net: &NetConfig,
    capacity: usize,
    resolution: u32,
) -> Result<Option<Resumed>, CheckpointError> {
    let invalid = |message: String| CheckpointError::Invalid {
        path: folder.to_path_buf(),
        message,
    };
    let state: State =
        serde_json::from_slice(state_text).map_err(|e| invalid(format!("{STATE_FILE}: {e}")))?;
    if state.format != FORMAT || state.key != key {
        return Ok(None);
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
    let replay = ReplayBuffer::read_from(&mut r, capacity, resolution, net.previous_action)
        .map_err(|m| invalid(format!("{REPLAY}: {m}")))?;
    let log = TrainingLog::read(folder)?;
    let best = match state.best {
        Some(mark) => {
            if !state.files.iter().any(|(n, _, _)| n == BEST) {
                return Err(invalid(format!(
                    "{STATE_FILE} names best weights but no {BEST}"
                )));
            }
            let (net, _) = QNet::load(net.clone(), &folder.join(BEST))?;
            Some(BestWeights { mark, net })
        }
        None => None,
    };
    Ok(Some(Resumed {
        counters: state.counters,
        online,
        target,
        opt,
        replay,
        log,
        best,
        folder: folder.to_path_buf(),
    }))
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
            dueling: false,
            previous_action: false,
        }
    }

    fn parts() -> (QNet, QNet, Adam, ReplayBuffer, TrainingLog) {
        let online = QNet::new(net(), 1).unwrap();
        let target = QNet::new(net(), 2).unwrap();
        let opt = online.adam(AdamConfig::default()).unwrap();
        let mut replay = ReplayBuffer::with_previous_action(10, 8, false).unwrap();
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
                    steps: 1,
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
        n.parameters()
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
    fn the_best_val_weights_round_trip_with_their_mark() {
        let dir = scratch("best");
        let c = Checkpoints::new(&dir, "dqn");
        let (online, target, opt, replay, log) = parts();
        let best = BestWeights {
            mark: BestMark {
                episodes_done: 4,
                val_accuracy: 0.75,
            },
            net: QNet::new(net(), 3).unwrap(),
        };
        let k = Counters {
            episodes_done: 6,
            env_steps: 40,
            grad_steps: 9,
        };
        c.save("key", k, &online, &target, &opt, &replay, &log, Some(&best))
            .unwrap();
        let Found::Resumable(r) = c.find("key", &net(), 10, 8, &|_| {}).unwrap() else {
            panic!("not resumable")
        };
        let b = r.best.expect("best weights resumed");
        assert_eq!(b.mark, best.mark);
        assert_eq!(params(&b.net), params(&best.net));
        assert_ne!(params(&b.net), params(&r.online));
        // Without best weights the state file says so, and none come back.
        let k2 = Counters {
            episodes_done: 8,
            ..k
        };
        c.save("key", k2, &online, &target, &opt, &replay, &log, None)
            .unwrap();
        let Found::Resumable(r) = c.find("key", &net(), 10, 8, &|_| {}).unwrap() else {
            panic!("not resumable")
        };
        assert!(r.best.is_none());
        let _ = std::fs::remove_dir_all(&dir);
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
        c.save("key", k, &online, &target, &opt, &replay, &log, None)
            .unwrap();
        let k2 = Counters {
            episodes_done: 10,
            ..k
        };
        use crate::dataset::atomic::SYNCED;
        SYNCED.with(|s| s.borrow_mut().clear());
        let folder = c
            .save("key", k2, &online, &target, &opt, &replay, &log, None)
            .unwrap();
        // Every file is on disk before the state file names it, and the folder's name too.
        let synced = SYNCED.with(|s| s.borrow().clone());
        for f in [ONLINE, TARGET, REPLAY, "episodes.csv"] {
            assert!(synced.contains(&folder.join(f)), "{f} synced: {synced:?}");
        }
        assert!(
            synced.contains(&folder) && synced.contains(&dir),
            "{synced:?}"
        );
        assert_eq!(c.folders().unwrap().len(), 1);
        let Found::Resumable(r) = c.find("key", &net(), 10, 8, &|_| {}).unwrap() else {
            panic!("not resumable")
        };
        assert_eq!(r.counters, k2);
        assert_eq!(params(&r.online), params(&online));
        assert_eq!(params(&r.target), params(&target));
        assert_eq!(r.opt.steps(), opt.steps());
        // The same transitions in the same order: the same bytes on disk.
        let bytes = |b: &ReplayBuffer| {
            let mut out = Vec::new();
            b.write_to(&mut out).unwrap();
            out
        };
        assert_eq!(bytes(&r.replay), bytes(&replay));
        assert_eq!(r.log, log);
        // Another configuration's key is stale, never resumed.
        assert!(matches!(
            c.find("other", &net(), 10, 8, &|_| {}).unwrap(),
            Found::Stale { .. }
        ));
        // A changed file is never resumed: it is set aside with a warning.
        std::fs::write(r.folder.join("episodes.csv"), "x").unwrap();
        let warned = std::cell::RefCell::new(Vec::new());
        let found = c
            .find("key", &net(), 10, 8, &|m| {
                warned.borrow_mut().push(m.to_string())
            })
            .unwrap();
        assert!(matches!(found, Found::None));
        let warned = warned.into_inner();
        assert!(
            warned.len() == 1 && warned[0].contains("episodes.csv"),
            "{warned:?}"
        );
        assert!(c.set_aside_path(10).exists() && !r.folder.exists());
        c.clear().unwrap();
        assert!(
            !c.set_aside_path(10).exists(),
            "clear removes set-aside folders"
        );
        assert!(matches!(
            c.find("key", &net(), 10, 8, &|_| {}).unwrap(),
            Found::None
        ));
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
        c.save("key", k, &online, &target, &opt, &replay, &log, None)
            .unwrap();
        // A crash while writing a later checkpoint: its folder has no state file.
        let partial = dir.join(".dqn.checkpoint-00000008");
        std::fs::create_dir_all(&partial).unwrap();
        std::fs::write(partial.join(ONLINE), "half").unwrap();
        let said = std::cell::RefCell::new(String::new());
        let note = |m: &str| said.borrow_mut().push_str(m);
        let Found::Resumable(r) = c.find("key", &net(), 10, 8, &note).unwrap() else {
            panic!("the complete checkpoint should be found")
        };
        assert_eq!(r.counters, k);
        assert!(!partial.exists());
        assert!(
            said.borrow()
                .contains("checkpoint after 8 episodes was not finished"),
            "the removal is said: {}",
            said.borrow()
        );
        // A checkpoint that does not load into the network is set aside, the tensor named.
        let other = NetConfig {
            dense: [5, 4],
            ..net()
        };
        let warned = std::cell::RefCell::new(String::new());
        let found = c
            .find("key", &other, 10, 8, &|m| warned.borrow_mut().push_str(m))
            .unwrap();
        assert!(matches!(found, Found::None));
        assert!(warned.borrow().contains("shape"), "{}", warned.borrow());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Copies a checkpoint folder (flat) to `to`.
    fn copy_folder(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }

    #[test]
    fn a_corrupt_checkpoint_is_set_aside_and_the_previous_one_resumed() {
        let dir = scratch("corrupt");
        let c = Checkpoints::new(&dir, "dqn");
        let (online, target, opt, replay, log) = parts();
        let k4 = Counters {
            episodes_done: 4,
            env_steps: 20,
            grad_steps: 3,
        };
        let k8 = Counters {
            episodes_done: 8,
            ..k4
        };
        let f4 = c
            .save("key", k4, &online, &target, &opt, &replay, &log, None)
            .unwrap();
        let kept = dir.join("kept");
        copy_folder(&f4, &kept);
        let f8 = c
            .save("key", k8, &online, &target, &opt, &replay, &log, None)
            .unwrap();
        copy_folder(&kept, &f4); // as if a crash came before the older one was removed
                                 // A power cut left the newest network half written (same length, other bytes).
        let bytes = std::fs::read(f8.join(ONLINE)).unwrap();
        std::fs::write(f8.join(ONLINE), vec![0u8; bytes.len()]).unwrap();
        let warned = std::cell::RefCell::new(String::new());
        let warn = |m: &str| warned.borrow_mut().push_str(m);
        let Found::Resumable(r) = c.find("key", &net(), 10, 8, &warn).unwrap() else {
            panic!("the previous checkpoint should be resumed")
        };
        assert_eq!(r.counters, k4);
        assert!(
            warned.borrow().contains("after 8 episodes"),
            "{}",
            warned.borrow()
        );
        assert!(warned.borrow().contains(ONLINE), "{}", warned.borrow());
        assert!(!f8.exists() && c.set_aside_path(8).exists());
        // A bad replay file in the only checkpoint, its state file agreeing: start afresh.
        std::fs::write(f4.join(REPLAY), b"not a replay buffer").unwrap();
        let state: State =
            serde_json::from_slice(&std::fs::read(f4.join(STATE_FILE)).unwrap()).unwrap();
        let files = state
            .files
            .iter()
            .map(|(n, ..)| {
                let (size, hash) = hash_file(&f4.join(n)).unwrap();
                (n.clone(), size, hash)
            })
            .collect();
        let state = State { files, ..state };
        std::fs::write(f4.join(STATE_FILE), serde_json::to_vec(&state).unwrap()).unwrap();
        let found = c.find("key", &net(), 10, 8, &warn).unwrap();
        assert!(matches!(found, Found::None));
        assert!(warned.borrow().contains(REPLAY), "{}", warned.borrow());
        c.clear().unwrap();
        assert_eq!(
            std::fs::read_dir(&dir).unwrap().count(),
            1,
            "only kept/ is left"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
