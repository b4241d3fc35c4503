//! The `report` stage's parameters.

use serde::{Deserialize, Serialize};

/// Parameters of a `report` stage. The report reads its evaluate stage's `metrics.json` and
/// `predictions.parquet`, and, found through the stage graph upstream of it, the train stages'
/// logs, the render stage's test frames and every stage's manifest (for provenance).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReportConfig {
    /// The evaluate stage whose results the report shows (exactly one).
    pub inputs: Vec<String>,
    /// Test frames in the strip of samples (label, marker ellipse and the agent's action drawn
    /// over each); 0 leaves the strip out.
    #[serde(default = "d_sample_frames")]
    pub sample_frames: usize,
    /// The evaluated policy whose per-policy figures (confusion matrix, ROC, states and actions,
    /// Q-values, sample frames) the report draws. Default: the first `dqn` policy by name, else
    /// the first policy by name.
    #[serde(default)]
    pub policy: Option<String>,
}

fn d_sample_frames() -> usize {
    8
}
