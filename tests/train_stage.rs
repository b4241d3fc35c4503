//! The train stage end to end on a tiny pipeline: both agents run, log every episode, evaluate
//! on the render stage's frames, and write a model that loads back; the same seed gives the
//! same model.

mod common;

use fovea::agent::log::TrainingLog;
use fovea::agent::{NetConfig, QNet};
use fovea::pipeline::parse;
use fovea::stage::run_pipeline;

const PIPELINE: &str = r#"
name: trtiny
seed: 3
threads: 2
stages:
  simulate:
    kind: simulate
    episodes: 6
    steps_per_episode: 12
  render:
    kind: render
    inputs: [simulate]
    resolution: 24
  dqn:
    kind: train
    inputs: [simulate, render]
    episodes: 6
    learning_starts: 30
    batch_size: 8
    target_update_every: 5
    eval_every: 3
    network: {channels: [4, 8, 8], dense: [16, 8], dropout: 0.5}
  tab:
    kind: train
    inputs: [simulate, render]
    agent: tabular
    episodes: 20
"#;

#[test]
fn both_agents_train_log_and_save_and_the_seed_fixes_the_model() {
    let a = common::scratch("train-a");
    let b = common::scratch("train-b");
    let p = parse(PIPELINE, "trtiny.yaml").unwrap();
    run_pipeline(&p, &a, true, false).unwrap();
    run_pipeline(&p, &b, true, false).unwrap();

    let dqn = a.join("datasets/trtiny/dqn");
    let log = TrainingLog::read(&dqn).unwrap();
    assert_eq!(log.episodes.len(), 6);
    assert!(log.episodes.iter().all(|e| e.length >= 1 && e.length <= 12));
    assert!(
        log.episodes.iter().any(|e| e.mean_loss.is_some()),
        "learning started"
    );
    // Evaluations after episodes 3 and 6, on train and val.
    assert_eq!(log.evals.len(), 4);
    assert!(log
        .evals
        .iter()
        .all(|e| (0.0..=1.0).contains(&e.accuracy_vs_oracle)));

    let cfg = NetConfig {
        resolution: 24,
        channels: [4, 8, 8],
        dense: [16, 8],
        actions: 4,
        dropout: 0.5,
    };
    let (net, adam) = QNet::load(cfg.clone(), &dqn.join("model.safetensors")).unwrap();
    assert!(
        adam.is_some(),
        "the optimiser state is saved with the model"
    );
    assert_eq!(net.param_count(), cfg.param_count());
    let wrong = NetConfig {
        channels: [4, 8, 9],
        ..cfg
    };
    assert!(
        QNet::load(wrong, &dqn.join("model.safetensors")).is_err(),
        "a mismatched network is refused"
    );

    let model_a = std::fs::read(dqn.join("model.safetensors")).unwrap();
    let model_b = std::fs::read(b.join("datasets/trtiny/dqn/model.safetensors")).unwrap();
    assert!(model_a == model_b, "same seed and threads, same weights");

    let tab = TrainingLog::read(&a.join("datasets/trtiny/tab")).unwrap();
    assert_eq!(tab.episodes.len(), 20);
    assert!(a.join("datasets/trtiny/tab/q_table.json").exists());
}
