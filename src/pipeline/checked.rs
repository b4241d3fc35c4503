//! The checked pipeline: its resolved configuration, where it came from, the order its stages
//! run in, and the content hashes that caching and provenance use.

use super::config::{PipelineConfig, StageConfig};
use super::ConfigError;
use std::path::{Path, PathBuf};

/// Version tags of the hashed serialisations: bump when the canonical form changes, so that
/// old hashes stop matching instead of matching something else.
const CONFIG_HASH_DOMAIN: &[u8] = b"fovea.pipeline-config.v1\n";
const STAGE_HASH_DOMAIN: &[u8] = b"fovea.stage-config.v1\n";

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

    /// Hex BLAKE3 of the resolved config's canonical JSON (struct fields in declaration order,
    /// stages sorted by name, defaults filled in): the same settings give the same hash however
    /// the YAML is formatted, commented or ordered, and whether a default is written or not.
    /// `threads` is left out: it changes how fast outputs are made, never what they are.
    pub(crate) fn config_hash(&self) -> String {
        let mut c = self.config.clone();
        c.threads = 0;
        hash_json(CONFIG_HASH_DOMAIN, &c)
    }

    /// Hex BLAKE3 of one stage's resolved config (its kind, inputs and parameters). It covers
    /// neither the stage's name nor the seed nor its inputs' configs: callers that cache a
    /// stage's output must combine it with those. A name that is no stage hashes as an absent
    /// stage (JSON null), which matches no real stage's hash.
    pub(crate) fn stage_hash(&self, name: &str) -> String {
        hash_json(STAGE_HASH_DOMAIN, &self.config.stages.get(name))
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
