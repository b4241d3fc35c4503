//! The train stage end to end on a tiny pipeline: both agents run, log every episode, evaluate
//! on the render stage's frames, and write a model that loads back; the same seed gives the
//! same model.

use crate::common;

use fovea::agent::log::TrainingLog;
use fovea::agent::{NetConfig, QNet};
use fovea::engine::run_pipeline;
use fovea::pipeline::parse;

/// The evaluate fixture's two agents without the evaluate stage: longer episodes, a DQN that
/// learns from step 30 and is evaluated every three episodes.
fn pipeline() -> String {
    common::tiny(
        "evtiny",
        &[
            "name=trtiny",
            "seed=3",
            "stages.simulate.steps_per_episode=12",
            "stages.simulate.splits=~",
            "stages.simulate.instrument=~",
            "stages.dqn.episodes=6",
            "stages.dqn.learning_starts=30",
            "stages.dqn.eval_every=3",
            "stages.evaluate=~",
        ],
    )
}

#[test]
fn both_agents_train_log_and_save_and_the_seed_fixes_the_model() {
    let a = common::scratch("train-a");
    let b = common::scratch("train-b");
    let p = parse(&pipeline(), "trtiny.yaml").unwrap();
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
        precision: Default::default(),
        dueling: false,
        previous_action: false,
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

/// A DQN of eight episodes that checkpoints after four.
fn resumable() -> String {
    common::tiny(
        "frames",
        &[
            "name=trresume",
            "stages.simulate.episodes=6",
            "stages.simulate.steps_per_episode=10",
            "stages.simulate.splits=~",
            "stages.render.resolution=16",
            "stages.dqn={kind: train, inputs: [simulate, render], episodes: 8, \
             episodes_per_round: 2, checkpoint_every: 4, learning_starts: 10, batch_size: 8, \
             train_every: 2, target_update_every: 3, eval_every: 4, \
             network: {channels: [2, 4, 4], dense: [8, 8], dropout: 0.5}}",
        ],
    )
}

fn run_cli(dir: &std::path::Path, abort_after_checkpoint: bool) -> std::process::Output {
    let file = dir.join("trresume.yaml");
    std::fs::write(&file, resumable()).unwrap();
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_fovea"));
    c.arg("run").arg(&file).arg("--out").arg(dir);
    c.env_remove(fovea::stage::train::FAULT_ABORT_AFTER_CHECKPOINT);
    if abort_after_checkpoint {
        c.env(fovea::stage::train::FAULT_ABORT_AFTER_CHECKPOINT, "1");
    }
    c.output().unwrap()
}

fn files_of(dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            let name = e.file_name().to_string_lossy().into_owned();
            (name, std::fs::read(e.path()).unwrap())
        })
        .filter(|(n, _)| n != "fovea-stage.json") // holds the wall time
        .collect();
    out.sort();
    out
}

#[test]
fn an_interrupted_train_stage_resumes_from_its_checkpoint_to_the_same_model() {
    let full = common::scratch("resume-full");
    let out = run_cli(&full, false);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let crash = common::scratch("resume-crash");
    let out = run_cli(&crash, true);
    assert!(!out.status.success(), "the fault hook should abort the run");
    let parent = crash.join("datasets/trresume");
    assert!(
        parent
            .join(".dqn.checkpoint-00000004/checkpoint.json")
            .exists(),
        "a complete checkpoint after 4 episodes"
    );
    assert!(!parent.join("dqn").exists(), "no finished-looking output");

    let out = run_cli(&crash, false);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("resuming from"), "{stderr}");
    assert!(stderr.contains("4 of 8 episodes done"), "{stderr}");
    // Model, optimiser state, target network and every log equal the uninterrupted run's.
    let a = files_of(&full.join("datasets/trresume/dqn"));
    let b = files_of(&parent.join("dqn"));
    assert_eq!(
        a.iter().map(|f| &f.0).collect::<Vec<_>>(),
        b.iter().map(|f| &f.0).collect::<Vec<_>>()
    );
    for ((name, x), (_, y)) in a.iter().zip(&b) {
        assert!(x == y, "{name} differs after resuming");
    }
    let log = TrainingLog::read(&parent.join("dqn")).unwrap();
    let played: u32 = log.episodes.iter().map(|e| e.length).sum();
    assert_eq!(
        log.steps.len(),
        played as usize,
        "one step row per step played"
    );
    // The checkpoint is gone once the output is committed.
    let left: Vec<String> = std::fs::read_dir(&parent)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("checkpoint"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn an_unusable_checkpoint_is_set_aside_and_force_starts_over() {
    let dir = common::scratch("resume-corrupt");
    let out = run_cli(&dir, true);
    assert!(!out.status.success(), "the fault hook should abort the run");
    let parent = dir.join("datasets/trresume");
    let ckpt = parent.join(".dqn.checkpoint-00000004");
    // A power cut left the network unreadable: training goes on from scratch, with a warning.
    std::fs::write(ckpt.join("online.safetensors"), b"torn").unwrap();
    let out = run_cli(&dir, false);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("unusable"), "{stderr}");
    assert!(!stderr.contains("resuming from"), "{stderr}");
    assert!(parent.join("dqn/model.safetensors").exists());

    // `--force` never resumes: it clears the checkpoints first.
    let file = dir.join("trresume.yaml");
    let crash = std::process::Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args(["run", "--force"])
        .arg(&file)
        .arg("--out")
        .arg(&*dir)
        .env(fovea::stage::train::FAULT_ABORT_AFTER_CHECKPOINT, "1")
        .output()
        .unwrap();
    assert!(
        !crash.status.success(),
        "the fault hook should abort the run"
    );
    assert!(ckpt.join("checkpoint.json").exists());
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args(["run", "--force"])
        .arg(&file)
        .arg("--out")
        .arg(&*dir)
        .env_remove(fovea::stage::train::FAULT_ABORT_AFTER_CHECKPOINT)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(!stderr.contains("resuming from"), "{stderr}");
    assert!(!ckpt.exists());
}

/// Rewrites `path` (a frames file) with `edit` applied to its rows and metadata.
fn rewrite_frames(
    path: &std::path::Path,
    edit: impl Fn(&mut Vec<fovea::dataset::FrameRecord>, &mut fovea::dataset::DatasetMeta),
) {
    let (mut rows, mut meta) = fovea::dataset::read_frames(path).unwrap();
    edit(&mut rows, &mut meta);
    let opts = fovea::dataset::WriteOptions {
        overwrite: true,
        ..Default::default()
    };
    let mut w = fovea::dataset::FrameWriter::create(path, &meta, opts).unwrap();
    for r in &rows {
        w.push(r).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn an_action_index_outside_the_action_set_is_a_stage_error_naming_file_row_and_value() {
    let dir = common::scratch("bad-action");
    let file = dir.join("p.yaml");
    let text = common::tiny(
        "frames",
        &[
            "name=badact",
            "seed=2",
            "stages.simulate.episodes=6",
            "stages.simulate.steps_per_episode=4",
            "stages.simulate.splits=~",
            "stages.render.resolution=16",
            "stages.tab={kind: train, inputs: [simulate, render], agent: tabular, episodes: 2}",
        ],
    );
    std::fs::write(&file, text).unwrap();
    let run = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_fovea"))
            .args(["--quiet", "run"])
            .arg(&file)
            .arg("--out")
            .arg(&*dir)
            .args(args)
            .output()
            .unwrap()
    };
    assert!(run(&["--until", "render"]).status.success());
    let train = dir.join("datasets/badact/render/train.parquet");
    let names = fovea::dataset::read_frames(&train).unwrap().1.action_names;
    // A file made elsewhere (`--only` uses the outputs as they are) that declares ten actions
    // and uses the tenth: not this pipeline's action set.
    rewrite_frames(&train, |rows, meta| {
        rows[1].state.action = Some(9);
        meta.action_names = (0..10).map(|i| format!("a{i}")).collect();
    });
    let out = run(&["--only", "tab"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "an error, not a panic: {err}");
    assert!(err.contains("is not this pipeline's"), "{err}");
    // The same index in a file with this pipeline's actions (4 or 5): outside the set.
    rewrite_frames(&train, |_, meta| meta.action_names.clone_from(&names));
    let out = run(&["--only", "tab"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "an error, not a panic: {err}");
    for part in ["render/train.parquet", "`action`", "row 1", " 9 "] {
        assert!(err.contains(part), "{part}: {err}");
    }
}

/// `train.augment` changes what the DQN and the supervised network learn from (their weights
/// differ from the run without it), is seeded (the same run twice gives the same weights), and
/// is refused for the tabular agent, which learns from no frames.
#[test]
fn augmented_training_is_seeded_and_changes_what_is_learnt() {
    let augment = "{gain: [0.6, 1.4], channel_gain: 0.15, noise_sigma: [0, 8], \
                   blur_probability: 0.3, cutout_probability: 0.3}";
    let sup = "stages.sup={kind: train, inputs: [simulate, render], agent: supervised, \
               episodes: 2, batch_size: 8, network: {channels: [4, 8, 8], dense: [16, 8]}}";
    let base = common::tiny(
        "evtiny",
        &["name=augtiny", "seed=3", "stages.evaluate=~", sup],
    );
    let with = common::tiny(
        "evtiny",
        &[
            "name=augtiny",
            "seed=3",
            "stages.evaluate=~",
            sup,
            &format!("stages.dqn.augment={augment}"),
            &format!("stages.sup.augment={augment}"),
        ],
    );
    let model = |text: &str, tag: &str, stage: &str| {
        let dir = common::scratch(&format!("train-aug-{tag}"));
        let p = parse(text, "augtiny.yaml").unwrap();
        run_pipeline(&p, &dir, true, false).unwrap();
        let m = std::fs::read(dir.join(format!("datasets/augtiny/{stage}/model.safetensors")));
        let other = if stage == "dqn" { "sup" } else { "dqn" };
        let o = std::fs::read(dir.join(format!("datasets/augtiny/{other}/model.safetensors")));
        (m.unwrap(), o.unwrap())
    };
    let (dqn_plain, sup_plain) = model(&base, "plain", "dqn");
    let (dqn_aug, sup_aug) = model(&with, "aug", "dqn");
    let (dqn_again, sup_again) = model(&with, "again", "dqn");
    assert_ne!(dqn_plain, dqn_aug, "the DQN learnt from augmented frames");
    assert_ne!(sup_plain, sup_aug, "the supervised network did too");
    assert_eq!(dqn_aug, dqn_again, "augmentation is seeded");
    assert_eq!(sup_aug, sup_again);

    let bad = common::tiny("evtiny", &["stages.tab.augment={gain: [0.5, 1.5]}"]);
    let e = parse(&bad, "bad.yaml").unwrap_err().to_string();
    assert!(
        e.contains("stages.tab.augment: expected no augment for the tabular agent"),
        "{e}"
    );
    let bad = common::tiny("evtiny", &["stages.dqn.augment={noise_sigma: [0, 100]}"]);
    let e = parse(&bad, "bad.yaml").unwrap_err().to_string();
    assert!(e.contains("stages.dqn.augment.noise_sigma"), "{e}");
}
