//! A stage's cache key, and why a stage is stale.
//!
//! The key hashes what a stage's outputs are a function of: its kind, its resolved parameters
//! (defaults filled in, formatting ignored; see `Pipeline::stage_hash`), the pipeline seed,
//! fovea's version and the content digests of its inputs' outputs. Parameters that depend on
//! the machine are keyed as resolved here (`stage::resolved_config`: a train stage's `auto`
//! precision as `fp32` or `bf16`). It leaves out `threads`
//! (it changes how fast, not what) and the stage's name. A stage whose key matches the lock
//! file's, and whose recorded outputs are present and unchanged, is up to date.

use super::hash::HashCache;
use super::lock::{LockEntry, OutputRecord};
use crate::pipeline::{Pipeline, StageKind};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

const KEY_DOMAIN: &[u8] = b"fovea.stage-key.v1\n";

/// What a stage would be made from now.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Expected {
    pub kind: String,
    pub key: String,
    pub seed: u64,
    /// A train stage's training seed, where the pipeline sets one (part of the key then).
    pub training_seed: Option<u64>,
    pub fovea_version: String,
    pub params: Value,
    pub inputs: BTreeMap<String, String>,
}

impl Expected {
    /// The lock entry recording a stage made from this with `outputs`.
    pub(crate) fn entry(&self, outputs: OutputRecord) -> LockEntry {
        LockEntry {
            kind: self.kind.clone(),
            key: self.key.clone(),
            seed: self.seed,
            training_seed: self.training_seed,
            fovea_version: self.fovea_version.clone(),
            params: self.params.clone(),
            inputs: self.inputs.clone(),
            outputs,
        }
    }
}

/// The key and its parts for `stage` of `pipeline`, given its inputs' output digests.
pub(crate) fn expected(
    pipeline: &Pipeline,
    stage: &str,
    inputs: BTreeMap<String, String>,
) -> Expected {
    let config = pipeline.stage(stage);
    let kind = config.map(|c| c.kind().name()).unwrap_or("").to_string();
    let mut params =
        serde_json::to_value(config.map(crate::stage::resolved_config)).unwrap_or(Value::Null);
    crate::pipeline::config::drop_options_left_off(&mut params);
    let seed = pipeline.config.seed;
    let fovea_version = env!("CARGO_PKG_VERSION").to_string();
    let mut h = blake3::Hasher::new();
    h.update(KEY_DOMAIN);
    let mut parts = serde_json::json!({
        "kind": kind,
        "params": params,
        "seed": seed,
        "fovea_version": fovea_version,
        "inputs": inputs,
    });
    // A train stage also draws from the training seed; keyed only where the file sets it, so
    // a pipeline without one keeps its keys.
    let training_seed = pipeline
        .config
        .training_seed
        .filter(|_| config.map(|c| c.kind()) == Some(StageKind::Train));
    if let Some(t) = training_seed {
        parts["training_seed"] = t.into();
    }
    // serde_json::Value maps are sorted, so this is canonical.
    h.update(parts.to_string().as_bytes());
    Expected {
        kind,
        key: h.finalize().to_hex().to_string(),
        seed,
        training_seed,
        fovea_version,
        params,
        inputs,
    }
}

/// Why a stage made as `old` is not what `new` asks for; None when the keys agree.
pub(crate) fn key_change(old: &LockEntry, new: &Expected, stage: &str) -> Option<String> {
    if old.key == new.key {
        return None;
    }
    if old.kind != new.kind {
        return Some(format!("kind changed ({} -> {})", old.kind, new.kind));
    }
    let mut changed = Vec::new();
    diff(
        &old.params,
        &new.params,
        &format!("stages.{stage}"),
        &mut changed,
    );
    if !changed.is_empty() {
        let n = changed.len();
        let mut shown: Vec<String> = changed.into_iter().take(3).collect();
        if n > 3 {
            shown.push(format!("and {} more", n - 3));
        }
        return Some(shown.join(", "));
    }
    if old.seed != new.seed {
        return Some(format!("seed changed ({} -> {})", old.seed, new.seed));
    }
    if old.training_seed != new.training_seed {
        let shown = |s: Option<u64>| s.map_or("none".to_string(), |s| s.to_string());
        return Some(format!(
            "training seed changed ({} -> {})",
            shown(old.training_seed),
            shown(new.training_seed)
        ));
    }
    if old.fovea_version != new.fovea_version {
        return Some(format!(
            "fovea version changed ({} -> {})",
            old.fovea_version, new.fovea_version
        ));
    }
    for (name, digest) in &new.inputs {
        if old.inputs.get(name) != Some(digest) {
            return Some(format!("input {name} changed"));
        }
    }
    Some("its key changed".into())
}

/// Field paths (with old -> new for scalars) where two parameter trees differ.
fn diff(old: &Value, new: &Value, path: &str, out: &mut Vec<String>) {
    match (old, new) {
        (Value::Object(a), Value::Object(b)) => {
            let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
            for k in keys {
                let null = Value::Null;
                diff(
                    a.get(k).unwrap_or(&null),
                    b.get(k).unwrap_or(&null),
                    &format!("{path}.{k}"),
                    out,
                );
            }
        }
        (a, b) if a == b => {}
        (Value::Array(_) | Value::Object(_), _) | (_, Value::Array(_) | Value::Object(_)) => {
            out.push(format!("{path} changed"))
        }
        (a, b) => out.push(format!("{path} changed ({a} -> {b})")),
    }
}

/// Checks that the recorded outputs are all present with the recorded content, and that the
/// folder holds nothing else; the reason otherwise.
pub(crate) fn verify(outputs: &OutputRecord, root: &Path, cache: &HashCache) -> Result<(), String> {
    let dir = root.join(&outputs.dir);
    if outputs.files.is_empty() {
        return Err(format!("{} records no files", outputs.dir));
    }
    for (name, f) in &outputs.files {
        let path = dir.join(name);
        match cache.hash(&path) {
            None => return Err(format!("{}/{name} is missing", outputs.dir)),
            Some((bytes, blake3)) if bytes != f.bytes || blake3 != f.blake3 => {
                return Err(format!("{}/{name} was modified", outputs.dir))
            }
            Some(_) => {}
        }
    }
    // The manifest is what readers go by: one that no longer parses is a changed stage.
    if let Err(e) = crate::store::Manifest::read(&dir) {
        return Err(format!(
            "{}: its manifest cannot be read ({e})",
            outputs.dir
        ));
    }
    // Readers read only the files the manifest lists (`store::split_files`); any other file in
    // the folder (a copied-in split, a `--shard` run after the merge) is output changed since
    // it was recorded.
    let listed: Vec<&str> = outputs.files.keys().map(String::as_str).collect();
    let unlisted = crate::store::unlisted_files(&dir, &listed)
        .map_err(|e| format!("{} cannot be listed: {e}", outputs.dir))?;
    if let Some(f) = unlisted.first() {
        let hint = if f.starts_with("shard=") {
            " (a --shard run after the merge?)"
        } else {
            ""
        };
        return Err(format!(
            "{}/{f} is not in its recorded outputs{hint}",
            outputs.dir
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dqn_stage_is_keyed_on_the_precision_it_resolves_to_here() {
        use crate::pipeline::overrides::{apply, Setting};
        let quick = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/quick.yaml");
        let base = crate::pipeline::load(&quick).unwrap();
        let with = |p: &str| {
            let s = Setting::parse(&format!("stages.dqn.network.precision={p}")).unwrap();
            apply(&base, &[s]).unwrap()
        };
        let key = |p: &Pipeline| expected(p, "dqn", BTreeMap::new()).key;
        let resolved = base.stage("dqn").map(crate::stage::resolved_config);
        let Some(crate::pipeline::config::StageConfig::Train(t)) = resolved else {
            panic!("quick.yaml has a dqn train stage")
        };
        let here = serde_json::to_value(t.network.precision).unwrap();
        let here = here.as_str().unwrap();
        assert!(here == "fp32" || here == "bf16", "auto resolves: {here}");
        let other = if here == "bf16" { "fp32" } else { "bf16" };
        assert_eq!(key(&base), key(&with(here)), "auto is keyed as {here}");
        assert_ne!(key(&base), key(&with(other)));
    }

    #[test]
    fn learner_options_added_later_are_keyed_only_when_set() {
        use crate::pipeline::overrides::{apply, Setting};
        let quick = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/quick.yaml");
        let base = crate::pipeline::load(&quick).unwrap();
        let with = |s: &[&str]| {
            let s: Vec<Setting> = s.iter().map(|s| Setting::parse(s).unwrap()).collect();
            apply(&base, &s).unwrap()
        };
        let key = |p: &Pipeline| expected(p, "dqn", BTreeMap::new());
        let off = with(&[
            "stages.dqn.advantage_learning=0",
            "stages.dqn.n_step=1",
            "stages.dqn.network.dueling=false",
            "stages.dqn.network.previous_action=false",
        ]);
        assert_eq!(key(&base).key, key(&off).key);
        let params = key(&base).params;
        assert!(params.get("advantage_learning").is_none(), "{params}");
        assert!(params.get("n_step").is_none(), "{params}");
        assert!(params["network"].get("dueling").is_none(), "{params}");
        assert!(
            params["network"].get("previous_action").is_none(),
            "{params}"
        );
        for set in [
            "stages.dqn.advantage_learning=0.5",
            "stages.dqn.n_step=3",
            "stages.dqn.network.dueling=true",
            "stages.dqn.network.previous_action=true",
        ] {
            let on = key(&with(&[set]));
            assert_ne!(key(&base).key, on.key, "{set}");
            assert!(key_change(&entry(&key(&base)), &on, "dqn").is_some());
        }
    }

    #[test]
    fn the_training_seed_keys_train_stages_only_and_only_when_set() {
        use crate::pipeline::overrides::{apply, Setting};
        let quick = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/quick.yaml");
        let base = crate::pipeline::load(&quick).unwrap();
        let seeded = |t: u64| {
            let s = Setting::parse(&format!("training_seed={t}")).unwrap();
            apply(&base, &[s]).unwrap()
        };
        let (three, four) = (seeded(3), seeded(4));
        for stage in ["simulate", "render", "evaluate", "report"] {
            let k = |p: &Pipeline| expected(p, stage, BTreeMap::new()).key;
            assert_eq!(k(&base), k(&three), "{stage} keeps its key");
        }
        let k = |p: &Pipeline| expected(p, "dqn", BTreeMap::new());
        assert_ne!(k(&base).key, k(&three).key);
        assert_ne!(k(&three).key, k(&four).key);
        assert_eq!(
            key_change(&entry(&k(&three)), &k(&four), "dqn").unwrap(),
            "training seed changed (3 -> 4)"
        );
        assert_eq!(
            key_change(&entry(&k(&base)), &k(&three), "dqn").unwrap(),
            "training seed changed (none -> 3)"
        );
        assert_eq!(base.training_seed(), base.config.seed);
        assert_eq!(three.training_seed(), 3);
    }

    fn pipeline(lr: &str) -> Pipeline {
        crate::pipeline::parse(
            &format!(
                "name: k\nseed: 1\nstages:\n  simulate: {{kind: simulate, episodes: 3, steps_per_episode: 3, splits: {{train: 0.34, val: 0.33, test: 0.33}}, eye: {{motion_mm: {lr}}}}}\n"
            ),
            "k.yaml",
        )
        .unwrap()
    }

    fn entry(e: &Expected) -> LockEntry {
        e.entry(OutputRecord {
            dir: "d".into(),
            files: BTreeMap::new(),
        })
    }

    #[test]
    fn the_key_follows_params_seed_and_inputs_but_not_threads() {
        let a = expected(&pipeline("0.0"), "simulate", BTreeMap::new());
        let mut threads = pipeline("0.0");
        threads.config.threads = 7;
        assert_eq!(expected(&threads, "simulate", BTreeMap::new()).key, a.key);
        let b = expected(&pipeline("0.05"), "simulate", BTreeMap::new());
        assert_ne!(a.key, b.key);
        let why = key_change(&entry(&a), &b, "simulate").unwrap();
        assert_eq!(why, "stages.simulate.eye.motion_mm changed (0.0 -> 0.05)");
        let mut seeded = pipeline("0.0");
        seeded.config.seed = 2;
        let c = expected(&seeded, "simulate", BTreeMap::new());
        assert_eq!(
            key_change(&entry(&a), &c, "simulate").unwrap(),
            "seed changed (1 -> 2)"
        );
        let with_input = expected(
            &pipeline("0.0"),
            "simulate",
            BTreeMap::from([("x".to_string(), "1".to_string())]),
        );
        assert_eq!(
            key_change(&entry(&a), &with_input, "simulate").unwrap(),
            "input x changed"
        );
        assert_eq!(key_change(&entry(&a), &a, "simulate"), None);
    }
}
