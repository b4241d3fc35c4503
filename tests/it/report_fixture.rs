//! The tiny pipeline the report tests run: simulate, render, a DQN and a tabular train stage and
//! the real evaluate stage over every policy kind; `report_only` then runs the report stage
//! alone over those outputs (so a test can rerun just the report).

use fovea::engine::run_pipeline;
use fovea::pipeline::{parse, Pipeline};
use fovea::report::sources::Sources;
use fovea::stage::{StageContext, StageSummary};
use std::path::Path;

/// The evaluate fixture with more episodes, a DQN of 4-channel layers evaluated every two
/// episodes, and the tabular agent's evaluations on.
pub fn pipeline() -> Pipeline {
    let text = crate::common::tiny(
        "evtiny",
        &[
            "name=rtiny",
            "seed=5",
            "stages.simulate.episodes=8",
            "stages.simulate.splits={train: 0.5, val: 0.25, test: 0.25}",
            "stages.dqn.eval_every=2",
            "stages.dqn.network={channels: [4, 4, 4], dense: [8, 8], dropout: 0.0}",
            "stages.tab.episodes=12",
            "stages.tab.eval_every=4",
        ],
    );
    parse(&text, "rtiny.yaml").unwrap()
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
