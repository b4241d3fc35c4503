//! Cases that once gave a wrong result without a word (issue 26), each as the user met it:
//! a stray file in a merged stage folder read as a split, and `fovea publish` mixing the
//! files of two runs; and a stage whose manifest no longer parses. Listed in
//! docs/reliability.md.

use crate::common;

use fovea::store::split_files;
use std::path::{Path, PathBuf};
use std::process::Command;

fn fovea(cmd: &str, file: &Path, out: &Path, args: &[&str]) -> (bool, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args(["--quiet", cmd])
        .arg(file)
        .arg("--out")
        .arg(out)
        .args(args)
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn ok(cmd: &str, file: &Path, out: &Path, args: &[&str]) -> String {
    let (success, stdout, stderr) = fovea(cmd, file, out, args);
    assert!(success, "fovea {cmd} {args:?}:\n{stdout}\n{stderr}");
    stdout
}

/// A scratch folder holding `pipeline` as `p.yaml`.
fn setup(tag: &str, pipeline: &str) -> (common::Scratch, PathBuf) {
    let dir = common::scratch(&format!("reliability-{tag}"));
    let file = dir.join("p.yaml");
    std::fs::write(&file, pipeline).unwrap();
    (dir, file)
}

const SHARDED: &str = "name: stray
seed: 21
threads: 2
stages:
  simulate:
    kind: simulate
    episodes: 6
    steps_per_episode: 6
    splits: {train: 0.5, val: 0.17, test: 0.33}
  render:
    kind: render
    inputs: [simulate]
    resolution: 16
  dqn:
    kind: train
    inputs: [simulate, render]
    episodes: 2
    learning_starts: 8
    batch_size: 4
    target_update_every: 5
    eval_every: 1
    network: {channels: [2, 2, 2], dense: [4, 4], dropout: 0.0}
";

/// A `train.parquet` copied into a merged render folder's top level (here a shard's test
/// split) is not the train split: readers read only what the manifest lists, `status` calls
/// the stage modified and names the file, and the next run refuses to go on rather than train
/// on it.
#[test]
fn a_file_copied_into_a_merged_stage_is_never_read_and_makes_the_stage_stale() {
    let (dir, file) = setup("stray", SHARDED);
    let out = dir.join("out");
    ok("run", &file, &out, &["--shard", "0/2"]);
    ok("run", &file, &out, &["--shard", "1/2"]);
    ok("merge", &file, &out, &[]);
    let render = out.join("datasets/stray/render");
    let listed = split_files(&render, "train.parquet").unwrap();
    assert!(!listed.is_empty(), "the merged shards' train files");
    assert!(ok("status", &file, &out, &[]).contains("render: up to date"));

    // A shard's test split, copied in as the train split.
    let test = split_files(&render, "test.parquet").unwrap();
    std::fs::copy(&test[0], render.join("train.parquet")).unwrap();
    assert_eq!(
        split_files(&render, "train.parquet").unwrap(),
        listed,
        "the train split is the listed shards"
    );
    let status = ok("status", &file, &out, &[]);
    assert!(
        status.contains(
            "render: stale, datasets/stray/render/train.parquet is not in its recorded outputs"
        ),
        "{status}"
    );
    assert!(
        status.contains("dqn: stale, input render is stale"),
        "{status}"
    );
    let (success, stdout, err) = fovea("run", &file, &out, &[]);
    assert!(!success, "{stdout}");
    assert!(
        err.contains("holds files fovea did not write (train.parquet)"),
        "{err}"
    );
    assert!(!out.join("datasets/stray/dqn").exists(), "nothing trained");
}

const EVALUATED: &str = "name: pub
seed: 5
threads: 2
stages:
  simulate:
    kind: simulate
    episodes: 4
    steps_per_episode: 6
    splits: {train: 0.5, val: 0.25, test: 0.25}
  render:
    kind: render
    inputs: [simulate]
    resolution: 16
  evaluate:
    kind: evaluate
    inputs: [simulate, render]
    episodes: 3
    steps_per_episode: 6
    bootstrap_resamples: 10
    policies:
      random: {kind: random}
      oracle: {kind: oracle}
  report:
    kind: report
    inputs: [evaluate]
    sample_frames: 2
";

/// `fovea publish` of a run whose evaluate stage was re-made with other settings after the
/// report refuses (the report is stale) and writes nothing; once the run is current again it
/// publishes one run's files, keeps the hand-written `notes.md` of the folder it replaces, and
/// leaves no temporary folder.
#[test]
fn publish_refuses_a_report_stale_against_its_evaluate_stage_and_keeps_notes() {
    let (dir, file) = setup("publish", EVALUATED);
    let out = dir.join("out");
    let dest = dir.join("results");
    ok("run", &file, &out, &[]);
    let more = ["--until", "evaluate", "-S", "stages.evaluate.episodes=4"];
    ok("run", &file, &out, &more);
    assert!(ok("status", &file, &out, &[]).contains("report: stale"));

    let (success, stdout, err) = fovea("publish", &file, &out, &["--dest", dest.to_str().unwrap()]);
    assert!(!success, "{stdout}");
    assert!(
        err.contains("publish: stage report is stale") && err.contains("nothing was published"),
        "{err}"
    );
    assert!(!dest.join("pub").exists(), "nothing published");

    ok("run", &file, &out, &[]);
    let publish = || ok("publish", &file, &out, &["--dest", dest.to_str().unwrap()]);
    publish();
    let published = dest.join("pub");
    std::fs::write(published.join("notes.md"), "# By hand\n").unwrap();
    publish();
    let read = |p: PathBuf| std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    assert_eq!(read(published.join("notes.md")), b"# By hand\n");
    for (name, from) in [
        ("predictions.parquet", out.join("datasets/pub/evaluate")),
        ("metrics.json", out.join("datasets/pub/evaluate")),
        ("report.md", out.join("reports/pub")),
    ] {
        assert_eq!(read(published.join(name)), read(from.join(name)), "{name}");
    }
    let metrics: serde_json::Value =
        serde_json::from_slice(&read(published.join("metrics.json"))).unwrap();
    assert_eq!(metrics["test_scenes"]["episodes"], 3);
    let hidden: Vec<_> = std::fs::read_dir(&dest)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(hidden.is_empty(), "{hidden:?}");
    assert!(dir.join("results.md").is_file());
}

/// While a run of the pipeline holds its run lock, `fovea publish` refuses instead of copying
/// files the run may be replacing.
#[test]
fn publish_refuses_while_a_run_holds_the_pipeline() {
    let (dir, file) = setup("publish-locked", EVALUATED);
    let out = dir.join("out");
    let dest = dir.join("results");
    ok("run", &file, &out, &[]);
    let guard = fovea::engine::runlock::acquire(
        &[out.join("datasets/pub"), dir.join("p.lock.yaml")],
        false,
    )
    .unwrap();
    let (success, _, err) = fovea("publish", &file, &out, &["--dest", dest.to_str().unwrap()]);
    assert!(!success && err.contains("another fovea run"), "{err}");
    assert!(!dest.join("pub").exists());
    drop(guard);
    ok("publish", &file, &out, &["--dest", dest.to_str().unwrap()]);
}

/// A stage manifest that no longer parses (here cut short) is not up to date: `status` says
/// the manifest cannot be read, and the next run refuses the folder saying the same, not that
/// it holds files fovea did not write; `--force` remakes it.
#[test]
fn an_unreadable_manifest_makes_its_stage_stale_and_is_named() {
    let (dir, file) = setup("manifest", SHARDED);
    let out = dir.join("out");
    ok("run", &file, &out, &["--until", "render"]);
    let manifest = out.join("datasets/stray/render/fovea-stage.json");
    let text = std::fs::read(&manifest).unwrap();
    std::fs::write(&manifest, &text[..text.len() / 2]).unwrap();
    let status = ok("status", &file, &out, &[]);
    assert!(
        status.contains("render: stale") && status.contains("its manifest cannot be read"),
        "{status}"
    );
    let (success, _, err) = fovea("run", &file, &out, &["--until", "render"]);
    assert!(!success);
    assert!(
        err.contains("its manifest cannot be read") && !err.contains("did not write"),
        "{err}"
    );
    ok("run", &file, &out, &["--until", "render", "--force=render"]);
    assert!(fovea::store::Manifest::read(&out.join("datasets/stray/render")).is_ok());
}
