//! The checked pipeline: its resolved configuration, where it came from, the order its stages
//! run in, and the content hashes that caching and provenance use.

use super::config::{drop_options_left_off, PipelineConfig, StageConfig};
use super::ConfigError;
use std::path::{Path, PathBuf};

/// Version tags of the hashed serialisations: bump when the canonical form changes, so that
/// old hashes stop matching instead of matching something else.
/// v2: JSON objects with sorted keys, and the train options left off dropped (as stage keys
/// drop them, `config::drop_options_left_off`), so adding an option does not change the hash of
/// a pipeline that leaves it off.
const CONFIG_HASH_DOMAIN: &[u8] = b"fovea.pipeline-config.v2\n";
const STAGE_HASH_DOMAIN: &[u8] = b"fovea.stage-config.v2\n";

/// A checked pipeline: its resolved config (defaults filled in), where it came from, and the
/// order its stages run in.
#[derive(Debug, Clone, PartialEq)]
pub struct Pipeline {
    pub config: PipelineConfig,
    /// The file it was read from (for [`Pipeline::parse`], the source name given).
    pub source: PathBuf,
    /// Stage names in dependency order (every stage after the stages it reads; ties by name).
    pub order: Vec<String>,
}

impl Pipeline {
    /// Reads and checks the pipeline file at `path`.
    pub fn load(path: &Path) -> Result<Pipeline, ConfigError> {
        super::load(path)
    }

    /// Checks pipeline YAML `text`; `source_name` names it in errors (usually its path).
    pub fn parse(text: &str, source_name: &str) -> Result<Pipeline, ConfigError> {
        super::parse(text, source_name)
    }

    /// Hex BLAKE3 of the resolved config's canonical JSON (keys sorted, defaults filled in, the
    /// train options left off dropped): the same settings give the same hash however the YAML
    /// is formatted, commented or ordered, whether a default is written or not, and whichever
    /// later fovea added an option the pipeline leaves off.
    /// `threads` is left out: it changes how fast outputs are made, never what they are.
    pub(crate) fn config_hash(&self) -> String {
        let mut c = self.config.clone();
        c.threads = 0;
        c.resources = None;
        let mut v = canonical(&c);
        if let Some(stages) = v.get_mut("stages").and_then(|s| s.as_object_mut()) {
            stages.values_mut().for_each(drop_options_left_off);
        }
        hash_json(CONFIG_HASH_DOMAIN, &v)
    }

    /// Hex BLAKE3 of one stage's resolved config (its kind, inputs and parameters). It covers
    /// neither the stage's name nor the seed nor its inputs' configs: callers that cache a
    /// stage's output must combine it with those. A name that is no stage hashes as an absent
    /// stage (JSON null), which matches no real stage's hash.
    pub(crate) fn stage_hash(&self, name: &str) -> String {
        let mut v = canonical(&self.config.stages.get(name));
        drop_options_left_off(&mut v);
        hash_json(STAGE_HASH_DOMAIN, &v)
    }

    /// The seed of every learner's own draws: `training_seed`, or the pipeline seed where the
    /// file leaves it out.
    pub(crate) fn training_seed(&self) -> u64 {
        self.config.training_seed.unwrap_or(self.config.seed)
    }

    /// The stage called `name`.
    pub(crate) fn stage(&self, name: &str) -> Option<&StageConfig> {
        self.config.stages.get(name)
    }

    /// The episode count of the simulate stage behind `stage` (itself, or the simulate stage a
    /// render stage reads, following first inputs); 0 if there is none.
    pub(crate) fn episodes_of(&self, stage: &str) -> u32 {
        let mut name = stage;
        for _ in 0..self.config.stages.len() {
            match self.stage(name) {
                Some(StageConfig::Simulate(c)) => return c.episodes,
                Some(s) => match s.inputs().first() {
                    Some(i) => name = i,
                    None => break,
                },
                None => break,
            }
        }
        0
    }
}

/// The JSON value of `value` (objects keyed in sorted order: `serde_json`'s map); null if it
/// does not serialise, which these types always do (string map keys only).
fn canonical<T: serde::Serialize>(value: &T) -> serde_json::Value {
    serde_json::to_value(value).unwrap_or(serde_json::Value::Null)
}

fn hash_json<T: serde::Serialize>(domain: &[u8], value: &T) -> String {
    let mut hasher = blake3::Hasher::new();
    hasher.update(domain);
    // Writing into a hasher cannot fail, and these types always serialise (string map keys
    // only; non-finite floats become null, and validation rejects them anyway).
    if let Err(e) = serde_json::to_writer(&mut hasher, value) {
        unreachable!("pipeline config failed to serialise to JSON: {e}");
    }
    hasher.finalize().to_hex().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_left_off_leave_both_hashes_as_they_were() {
        let quick = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/quick.yaml");
        let p = Pipeline::load(&quick).unwrap();
        // The hash a fovea without the options would have given: the same JSON without them.
        let mut c = p.config.clone();
        c.threads = 0;
        c.resources = None;
        let mut v = serde_json::to_value(&c).unwrap();
        let stages = v["stages"].as_object_mut().unwrap();
        for s in stages.values_mut() {
            let s = s.as_object_mut().unwrap();
            if s["kind"] == "train" {
                assert!(s.remove("n_step").is_some() && s.remove("advantage_learning").is_some());
                let net = s
                    .get_mut("network")
                    .and_then(|n| n.as_object_mut())
                    .unwrap();
                assert!(net.remove("dueling").is_some());
                assert!(net.remove("previous_action").is_some());
            }
        }
        assert_eq!(hash_json(CONFIG_HASH_DOMAIN, &v), p.config_hash());
        let dqn = v["stages"]["dqn"].clone();
        assert_eq!(hash_json(STAGE_HASH_DOMAIN, &dqn), p.stage_hash("dqn"));
        // Set, an option is hashed like any other setting.
        let mut on = p.clone();
        if let Some(StageConfig::Train(t)) = on.config.stages.get_mut("dqn") {
            t.n_step = 3;
        }
        assert_ne!(on.config_hash(), p.config_hash());
        assert_ne!(on.stage_hash("dqn"), p.stage_hash("dqn"));
        assert_eq!(on.stage_hash("simulate"), p.stage_hash("simulate"));
    }
}
