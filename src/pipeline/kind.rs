//! The stage kinds, and everything the engine and the store ask of a kind. No other code
//! compares kind names: a new kind is one variant here and one arm in `stage::run_stage`.

use serde::{Deserialize, Serialize};

/// What a stage does, as written in YAML (`kind: render`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StageKind {
    Simulate,
    Render,
    Train,
    Evaluate,
    Report,
}

impl StageKind {
    /// Every kind, in the order error messages list them.
    pub(crate) const ALL: [StageKind; 5] = [
        StageKind::Simulate,
        StageKind::Render,
        StageKind::Train,
        StageKind::Evaluate,
        StageKind::Report,
    ];

    /// The kind as written in YAML.
    pub(crate) fn name(self) -> &'static str {
        match self {
            StageKind::Simulate => "simulate",
            StageKind::Render => "render",
            StageKind::Train => "train",
            StageKind::Evaluate => "evaluate",
            StageKind::Report => "report",
        }
    }

    /// The kind written `name` in YAML.
    pub(crate) fn from_name(name: &str) -> Option<StageKind> {
        StageKind::ALL.into_iter().find(|k| k.name() == name)
    }

    /// Whether `--shard K/N` slices this kind: the per-episode dataset stages.
    pub(crate) fn shards(self) -> bool {
        matches!(self, StageKind::Simulate | StageKind::Render)
    }

    /// Whether a sweep may hard-link this kind's files from an identical stage of another
    /// variant instead of making them again: stages whose outputs depend only on their key.
    /// Evaluate and report stages name their variant in their outputs, so they always run.
    pub(crate) fn linkable(self) -> bool {
        matches!(
            self,
            StageKind::Simulate | StageKind::Render | StageKind::Train
        )
    }
}

impl std::fmt::Display for StageKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_match_serde() {
        for k in StageKind::ALL {
            assert_eq!(StageKind::from_name(k.name()), Some(k));
            let yaml = serde_yaml::to_string(&k).unwrap();
            assert_eq!(yaml.trim(), k.name());
        }
        assert_eq!(StageKind::from_name("nope"), None);
    }
}
