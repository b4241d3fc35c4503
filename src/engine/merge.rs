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
use super::lock::{FileRecord, LockFile, Outputs};
use super::{runlock, EngineError};
use crate::pipeline::Pipeline;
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
        // Per stage: the digest of each shard's outputs (for its consumers' keys) and of the
        // merged outputs.
        let mut shard_digests: BTreeMap<String, Vec<String>> = BTreeMap::new();
        let mut merged_digests: BTreeMap<String, String> = BTreeMap::new();
        for name in &p.order {
            let Some(stage) = p.stage(name) else { continue };
            if !stage.kind().shards() {
                continue;
            }
            let m = merge_stage(
                p,
                name,
                opts,
                &cache,
                &mut lock,
                &mut shard_digests,
                &mut merged_digests,
            )?;
            merged.push(m);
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

#[allow(clippy::too_many_arguments)]
fn merge_stage(
    p: &Pipeline,
    name: &str,
    opts: &MergeOptions,
    cache: &HashCache,
    lock: &mut LockFile,
    shard_digests: &mut BTreeMap<String, Vec<String>>,
    merged_digests: &mut BTreeMap<String, String>,
) -> Result<Merged, EngineError> {
    let stage = p
        .stage(name)
        .ok_or_else(|| err(format!("{name}: no such stage")))?;
    let stage_dir = store::Outputs::new(&opts.root, &p.config.name).stage(name);
    // Merging writes the stage folder's manifest: over an unsharded run's outputs it would
    // disown their files.
    let unsharded = match Manifest::read(&stage_dir) {
        Ok(m) => m
            .files
            .iter()
            .find(|(f, _)| !f.starts_with("shard="))
            .map(|(f, _)| f.clone()),
        Err(_) => None,
    };
    // The shard folders present, by index.
    let mut found: BTreeMap<u32, (PathBuf, Manifest)> = BTreeMap::new();
    let mut loose = unsharded.into_iter().collect::<Vec<_>>();
    if let Ok(entries) = std::fs::read_dir(&stage_dir) {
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
    let count = match (opts.shards, found.iter().next()) {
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
    let episodes = p.episodes_of(name);
    let mut files = BTreeMap::new();
    let mut digests = Vec::new();
    let mut rows = 0u64;
    let mut wall_s = 0.0;
    let mut peak = None;
    for (k, (dir, m)) in &found {
        let shard = Shard { index: *k, count };
        if m.shard != Some(shard.info(episodes)) {
            return Err(err(format!(
                "{name}: shard {k} holds {:?}, expected episodes {:?} of a run in {count} shards",
                m.shard,
                shard.episodes(episodes)
            )));
        }
        let inputs: BTreeMap<String, String> = stage
            .inputs()
            .iter()
            .map(|i| {
                let d = shard_digests
                    .get(i)
                    .and_then(|d| d.get(*k as usize))
                    .cloned()
                    .unwrap_or_default();
                (i.clone(), d)
            })
            .collect();
        let expected = key::expected(p, name, inputs);
        if m.key.as_deref() != Some(expected.key.as_str()) {
            return Err(err(format!(
                "{name}: shard {k} was made from other settings or inputs than this pipeline's \
                 (rerun it with the same file, -S settings and fovea version)"
            )));
        }
        let mut shard_files = BTreeMap::new();
        for (file, bytes) in &m.files {
            let blake3 = m.hashes.get(file).cloned().unwrap_or_default();
            shard_files.insert(
                file.clone(),
                FileRecord {
                    bytes: *bytes,
                    blake3: blake3.clone(),
                },
            );
            files.insert(
                format!("shard={k}/{file}"),
                FileRecord {
                    bytes: *bytes,
                    blake3,
                },
            );
        }
        let outputs = Outputs {
            dir: rel(&opts.root, dir),
            files: shard_files,
        };
        key::verify(&outputs, &opts.root, cache)
            .map_err(|why| err(format!("{name}: shard {k}: {why}")))?;
        digests.push(outputs.digest());
        rows += m.rows;
        wall_s += m.wall_s;
        peak = peak.max(m.peak_rss_bytes);
    }
    shard_digests.insert(name.to_string(), digests);
    let inputs: BTreeMap<String, String> = stage
        .inputs()
        .iter()
        .map(|i| {
            (
                i.clone(),
                merged_digests.get(i).cloned().unwrap_or_default(),
            )
        })
        .collect();
    let expected = key::expected(p, name, inputs);
    let outputs = Outputs {
        dir: rel(&opts.root, &stage_dir),
        files,
    };
    merged_digests.insert(name.to_string(), outputs.digest());
    let manifest = Manifest {
        pipeline: p.config.name.clone(),
        stage: name.to_string(),
        kind: stage.kind(),
        config_hash: p.config_hash(),
        stage_hash: p.stage_hash(name),
        fovea_version: env!("CARGO_PKG_VERSION").to_string(),
        files: outputs
            .files
            .iter()
            .map(|(n, f)| (n.clone(), f.bytes))
            .collect(),
        rows,
        wall_s,
        key: Some(expected.key.clone()),
        hashes: outputs
            .files
            .iter()
            .map(|(n, f)| (n.clone(), f.blake3.clone()))
            .collect(),
        peak_rss_bytes: peak,
        shard: None,
        linked_from: None,
        train: Default::default(),
    };
    manifest
        .write(&stage_dir)
        .map_err(|e| err(format!("{name}: {e}")))?;
    lock.set(&p.config.name, name, expected.entry(outputs));
    Ok(Merged {
        pipeline: p.config.name.clone(),
        stage: name.to_string(),
        shards: count,
        rows,
    })
}
