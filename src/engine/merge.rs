//! `fovea merge`: after every `fovea run --shard K/N` has finished, checks that the shards of
//! each simulate and render stage are all there and belong together, then records each merged
//! stage (a manifest in the stage folder and an entry in the lock file), so that the next
//! `fovea run` finds them up to date and runs the stages after them on the whole dataset.
//!
//! Shards belong together when each carries the key this pipeline gives it: the same kind,
//! parameters, seed and fovea version, and, for a render shard, made from the simulate shard of
//! the same index as it is now. Every file must still have the hash its manifest recorded.

use super::hash::HashCache;
use super::key;
use super::lock::{FileRecord, LockFile, OutputRecord};
use super::{runlock, EngineError};
use crate::pipeline::{Pipeline, StageKind};
use crate::store::{self, Manifest, Shard};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What to merge.
#[derive(Debug, Clone)]
pub struct MergeOptions {
    pub root: PathBuf,
    pub lock_path: PathBuf,
    /// The shard count expected; None: as the shards' manifests say.
    pub shards: Option<u32>,
    pub wait: bool,
}

/// One merged stage.
#[derive(Debug, Clone, PartialEq)]
pub struct Merged {
    pub pipeline: String,
    pub stage: String,
    pub shards: u32,
    pub rows: u64,
}

fn err(s: String) -> EngineError {
    EngineError::Merge(s)
}

/// Merges the sharded stages of each pipeline.
pub fn merge(pipelines: &[Pipeline], opts: &MergeOptions) -> Result<Vec<Merged>, EngineError> {
    if opts.shards == Some(0) {
        return Err(err(
            "--shards 0: a sharded run has at least one shard (N >= 1)".into(),
        ));
    }
    let mut guarded: Vec<PathBuf> = pipelines
        .iter()
        .map(|p| store::Outputs::new(&opts.root, &p.config.name).datasets())
        .collect();
    guarded.push(opts.lock_path.clone());
    let _guard = runlock::acquire(&guarded, opts.wait)?;
    let mut lock = LockFile::read(&opts.lock_path)?;
    let cache = HashCache::open(&opts.root);
    let mut merged = Vec::new();
    for p in pipelines {
        let mut digests = Digests::default();
        for name in &p.order {
            let Some(stage) = p.stage(name) else { continue };
            if !stage.kind().shards() {
                continue;
            }
            merged.push(merge_stage(p, name, opts, &cache, &mut lock, &mut digests)?);
        }
    }
    lock.write(&opts.lock_path)?;
    cache.save();
    Ok(merged)
}

fn rel(root: &Path, dir: &Path) -> String {
    dir.strip_prefix(root)
        .unwrap_or(dir)
        .to_string_lossy()
        .into_owned()
}

/// Per stage merged so far: the digest of each shard's outputs (for its consumers' shard keys)
/// and of the merged outputs (for its consumers' merged keys).
#[derive(Default)]
struct Digests {
    shards: BTreeMap<String, Vec<String>>,
    merged: BTreeMap<String, String>,
}

/// Checks the shards of one stage and records the merged stage (manifest and lock entry).
fn merge_stage(
    p: &Pipeline,
    name: &str,
    opts: &MergeOptions,
    cache: &HashCache,
    lock: &mut LockFile,
    digests: &mut Digests,
) -> Result<Merged, EngineError> {
    let stage = p
        .stage(name)
        .ok_or_else(|| err(format!("{name}: no such stage")))?;
    let stage_dir = store::Outputs::new(&opts.root, &p.config.name).stage(name);
    let found = shard_folders(name, &stage_dir)?;
    let count = shard_count(name, &stage_dir, &found, opts.shards)?;
    let episodes = p.episodes_of(name);
    let mut files = BTreeMap::new();
    let mut shard_digests = Vec::new();
    let mut totals = Totals::default();
    for (k, (dir, m)) in &found {
        let shard = Shard { index: *k, count };
        if m.shard != Some(shard.info(episodes)) {
            return Err(err(format!(
                "{name}: shard {k} holds {:?}, expected episodes {:?} of a run in {count} shards",
                m.shard,
                shard.episodes(episodes)
            )));
        }
        let inputs = input_digests(stage.inputs(), |i| {
            digests.shards.get(i).and_then(|d| d.get(*k as usize))
        });
        if m.key.as_deref() != Some(key::expected(p, name, inputs).key.as_str()) {
            return Err(err(format!(
                "{name}: shard {k} was made from other settings or inputs than this pipeline's \
                 (rerun it with the same file, -S settings and fovea version)"
            )));
        }
        let outputs = OutputRecord {
            dir: rel(&opts.root, dir),
            files: recorded_files(m),
        };
        key::verify(&outputs, &opts.root, cache)
            .map_err(|why| err(format!("{name}: shard {k}: {why}")))?;
        for (file, f) in &outputs.files {
            files.insert(format!("shard={k}/{file}"), f.clone());
        }
        shard_digests.push(outputs.digest());
        totals.add(m);
    }
    digests.shards.insert(name.to_string(), shard_digests);
    let inputs = input_digests(stage.inputs(), |i| digests.merged.get(i));
    let expected = key::expected(p, name, inputs);
    let outputs = OutputRecord {
        dir: rel(&opts.root, &stage_dir),
        files,
    };
    digests.merged.insert(name.to_string(), outputs.digest());
    merged_manifest(p, name, stage.kind(), &outputs, &totals, &expected.key)
        .write(&stage_dir)
        .map_err(|e| err(format!("{name}: {e}")))?;
    lock.set(&p.config.name, name, expected.entry(outputs));
    Ok(Merged {
        pipeline: p.config.name.clone(),
        stage: name.to_string(),
        shards: count,
        rows: totals.rows,
    })
}

/// Each input's digest as `digest` finds it (empty when it has none).
fn input_digests<'a>(
    inputs: &[String],
    digest: impl Fn(&str) -> Option<&'a String>,
) -> BTreeMap<String, String> {
    inputs
        .iter()
        .map(|i| (i.clone(), digest(i).cloned().unwrap_or_default()))
        .collect()
}

/// The files a manifest lists, with their recorded sizes and hashes.
fn recorded_files(m: &Manifest) -> BTreeMap<String, FileRecord> {
    m.files
        .iter()
        .map(|(file, bytes)| {
            let blake3 = m.hashes.get(file).cloned().unwrap_or_default();
            (
                file.clone(),
                FileRecord {
                    bytes: *bytes,
                    blake3,
                },
            )
        })
        .collect()
}

/// The `shard=K` folders of a stage folder, by index, each with its manifest. Refuses a folder
/// that holds an unsharded run's outputs: merging writes the stage folder's manifest, which
/// would disown their files.
fn shard_folders(
    name: &str,
    stage_dir: &Path,
) -> Result<BTreeMap<u32, (PathBuf, Manifest)>, EngineError> {
    let mut loose: Vec<String> = match Manifest::read(stage_dir) {
        Ok(m) => m
            .files
            .iter()
            .find(|(f, _)| !f.starts_with("shard="))
            .map(|(f, _)| f.clone())
            .into_iter()
            .collect(),
        Err(_) => Vec::new(),
    };
    let mut found = BTreeMap::new();
    if let Ok(entries) = std::fs::read_dir(stage_dir) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            let Some(k) = n.strip_prefix("shard=").and_then(|k| k.parse::<u32>().ok()) else {
                if !n.starts_with('.') && n != store::MANIFEST && !loose.contains(&n) {
                    loose.push(n);
                }
                continue;
            };
            let m = Manifest::read(&e.path()).map_err(|e| {
                err(format!(
                    "{name}: shard {k} is unfinished or not fovea's ({e})"
                ))
            })?;
            found.insert(k, (e.path(), m));
        }
    }
    if !loose.is_empty() {
        loose.sort();
        return Err(err(format!(
            "{name}: {} holds an unsharded run's outputs ({}); merge joins only the shard=K \
             folders of fovea run --shard K/N",
            stage_dir.display(),
            loose.join(", ")
        )));
    }
    Ok(found)
}

/// The shard count: `expected` (`--shards`) or as the first shard records it; every shard
/// `0..count` must be there, and none beyond.
fn shard_count(
    name: &str,
    stage_dir: &Path,
    found: &BTreeMap<u32, (PathBuf, Manifest)>,
    expected: Option<u32>,
) -> Result<u32, EngineError> {
    let count = match (expected, found.iter().next()) {
        (_, None) => {
            return Err(err(format!(
                "{name}: no shards in {} (run fovea run --shard K/N first)",
                stage_dir.display()
            )))
        }
        (Some(n), _) => n,
        (None, Some((k, (_, m)))) => match m.shard {
            Some(s) if s.count > 0 => s.count,
            _ => {
                return Err(err(format!(
                    "{name}: shard {k}'s manifest records no shard count"
                )))
            }
        },
    };
    let missing: Vec<String> = (0..count)
        .filter(|k| !found.contains_key(k))
        .map(|k| k.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(err(format!(
            "{name}: shards {} of {count} are missing from {}",
            missing.join(", "),
            stage_dir.display()
        )));
    }
    if let Some(extra) = found.keys().find(|&&k| k >= count) {
        return Err(err(format!(
            "{name}: shard {extra} does not belong to a run in {count} shards"
        )));
    }
    Ok(count)
}

/// What the shards' manifests add up to.
#[derive(Default)]
struct Totals {
    rows: u64,
    wall_s: f64,
    peak_rss_bytes: Option<u64>,
}

impl Totals {
    fn add(&mut self, m: &Manifest) {
        self.rows += m.rows;
        self.wall_s += m.wall_s;
        self.peak_rss_bytes = self.peak_rss_bytes.max(m.peak_rss_bytes);
    }
}

/// The merged stage folder's manifest: every shard's files as `shard=K/<file>`.
fn merged_manifest(
    p: &Pipeline,
    name: &str,
    kind: StageKind,
    outputs: &OutputRecord,
    totals: &Totals,
    key: &str,
) -> Manifest {
    Manifest {
        pipeline: p.config.name.clone(),
        stage: name.to_string(),
        kind,
        config_hash: p.config_hash(),
        stage_hash: p.stage_hash(name),
        fovea_version: env!("CARGO_PKG_VERSION").to_string(),
        files: outputs
            .files
            .iter()
            .map(|(n, f)| (n.clone(), f.bytes))
            .collect(),
        rows: totals.rows,
        wall_s: totals.wall_s,
        key: Some(key.to_string()),
        hashes: outputs
            .files
            .iter()
            .map(|(n, f)| (n.clone(), f.blake3.clone()))
            .collect(),
        peak_rss_bytes: totals.peak_rss_bytes,
        shard: None,
        linked_from: None,
        train: Default::default(),
    }
}
