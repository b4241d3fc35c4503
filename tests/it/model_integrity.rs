//! A trained network whose file holds a NaN weight is refused where it is loaded, with the file
//! and the tensor named, instead of being evaluated (a NaN Q-value never wins an argmax, so the
//! policy would act, and be scored, without a word).

use crate::common;

use std::path::Path;
use std::process::Command;

const PIPELINE: &str = "name: integrity
seed: 4
threads: 2
stages:
  simulate:
    kind: simulate
    episodes: 6
    steps_per_episode: 10
    splits: {train: 0.5, val: 0.17, test: 0.33}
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
    eval_every: 4
    network: {channels: [4, 8, 8], dense: [16, 8], dropout: 0.5}
  evaluate:
    kind: evaluate
    inputs: [simulate, render, dqn]
    episodes: 2
    steps_per_episode: 8
    bootstrap_resamples: 20
    policies:
      dqn: {kind: dqn, model: dqn}
      random: {kind: random}
";

/// Runs `fovea --quiet run FILE --out OUT <args>`; (success, stderr).
fn run(file: &Path, out: &Path, args: &[&str]) -> (bool, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args(["--quiet", "run"])
        .arg(file)
        .arg("--out")
        .arg(out)
        .args(args)
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// Overwrites element `index` of the f32 tensor `name` of a safetensors file with NaN, in
/// place (the file keeps its size and every other byte): an 8-byte little-endian header
/// length, the JSON header with each tensor's `data_offsets`, then the data.
fn poison(path: &Path, name: &str, index: usize) {
    let mut bytes = std::fs::read(path).unwrap();
    let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + len]).unwrap();
    let entry = &header[name];
    assert_eq!(entry["dtype"], "F32", "{entry}");
    let start = entry["data_offsets"][0].as_u64().unwrap() as usize;
    let at = 8 + len + start + 4 * index;
    bytes[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn a_model_with_a_nan_weight_is_refused_by_evaluate() {
    let dir = common::scratch("model-integrity");
    let file = dir.join("integrity.yaml");
    std::fs::write(&file, PIPELINE).unwrap();
    let out = dir.join("out");
    let (ok, err) = run(&file, &out, &[]);
    assert!(ok, "the clean run failed:\n{err}");
    let model = out.join("datasets/integrity/dqn/model.safetensors");
    poison(&model, "dense2.weight", 5);
    let (ok, err) = run(&file, &out, &["--only", "evaluate", "--force"]);
    assert!(!ok, "evaluate accepted a model with a NaN weight:\n{err}");
    assert!(
        err.contains("model.safetensors")
            && err.contains("\"dense2.weight\"")
            && err.contains("non-finite"),
        "{err}"
    );
}
