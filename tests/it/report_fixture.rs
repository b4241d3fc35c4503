//! The tiny pipeline the report tests run: simulate, render, a DQN and a tabular train stage and
//! the real evaluate stage over every policy kind; `report_only` then runs the report stage
//! alone over those outputs (so a test can rerun just the report).

use fovea::engine::run_pipeline;
use fovea::pipeline::{parse, Pipeline};
use fovea::report::sources::Sources;
use fovea::stage::{StageContext, StageSummary};
use std::path::Path;

pub const PIPELINE: &str = r#"
name: rtiny
seed: 5
threads: 2
stages:
  simulate:
    kind: simulate
    episodes: 8
    steps_per_episode: 10
    splits: {train: 0.5, val: 0.25, test: 0.25}
    instrument: {quick_move_rate_hz: 1.5}
  render:
    kind: render
    inputs: [simulate]
    resolution: 24
  dqn:
    kind: train
    inputs: [simulate, render]
    episodes: 4
    learning_starts: 20
    batch_size: 8
    target_update_every: 5
    eval_every: 2
    network: {channels: [4, 4, 4], dense: [8, 8], dropout: 0.0}
  tab:
    kind: train
    inputs: [simulate, render]
    agent: tabular
    episodes: 12
    eval_every: 4
  evaluate:
    kind: evaluate
    inputs: [simulate, render, dqn, tab]
    episodes: 3
    steps_per_episode: 12
    bootstrap_resamples: 50
    policies:
      dqn: {kind: dqn, model: dqn}
      tabular: {kind: tabular, model: tab}
      servo: {kind: visual_servo}
      random: {kind: random}
      oracle: {kind: oracle}
"#;

pub fn pipeline() -> Pipeline {
    parse(PIPELINE, "rtiny.yaml").unwrap()
}

/// Runs the tiny pipeline under `root`, then the report stage.
pub fn make_report(root: &Path, p: &Pipeline) -> Result<StageSummary, fovea::stage::StageError> {
    run_pipeline(p, root, true, false).unwrap();
    report_only(root, p, false)
}

/// Runs only the report stage over what is under `root`.
pub fn report_only(
    root: &Path,
    p: &Pipeline,
    force: bool,
) -> Result<StageSummary, fovea::stage::StageError> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let ctx = StageContext {
        pipeline: p,
        root: root.to_path_buf(),
        quiet: true,
        force,
        pool: &pool,
        key: None,
        shard: None,
    };
    let cfg: fovea::pipeline::config::ReportConfig =
        serde_yaml::from_str("{inputs: [evaluate], sample_frames: 6}").unwrap();
    let sources = Sources::resolve(p, root, &cfg.inputs).unwrap();
    fovea::stage::report::run_with(&ctx, "report", &cfg, &sources)
}
