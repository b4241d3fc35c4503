//! Safety of `fovea run`: a second run of the same pipeline waits or refuses; a run killed at
//! any moment leaves consistent outputs and lock file, and the next run redoes only what was
//! not finished.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn pipeline(episodes: u32, steps: u32) -> String {
    pipeline_with(episodes, steps, &[])
}

/// The frames fixture as `safe`, with `extra` settings.
fn pipeline_with(episodes: u32, steps: u32, extra: &[&str]) -> String {
    let (episodes, steps) = (
        format!("stages.simulate.episodes={episodes}"),
        format!("stages.simulate.steps_per_episode={steps}"),
    );
    let mut settings = vec![
        "name=safe",
        "seed=11",
        episodes.as_str(),
        steps.as_str(),
        "stages.simulate.splits={train: 0.5, val: 0.25, test: 0.25}",
        "stages.render.resolution=32",
    ];
    settings.extend_from_slice(extra);
    common::tiny("frames", &settings)
}

fn fovea(file: &Path, out: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fovea"));
    c.args(["--quiet", "run"])
        .arg(file)
        .arg("--out")
        .arg(out)
        .args(args);
    c
}

fn setup(tag: &str, episodes: u32, steps: u32) -> (common::Scratch, PathBuf, PathBuf) {
    let dir = common::scratch(&format!("engine-safety-{tag}"));
    let file = dir.join("p.yaml");
    std::fs::write(&file, pipeline(episodes, steps)).unwrap();
    let out = dir.join("out");
    (dir, file, out)
}

fn run_ok(file: &Path, out: &Path) -> String {
    let o = fovea(file, out, &[]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn a_second_run_refuses_or_waits_while_one_holds_the_pipeline() {
    let (_dir, file, out) = setup("busy", 3, 4);
    // Stand in for a first run: hold the guards `fovea run` takes.
    let held = fovea::engine::runlock::acquire(&[out.join("datasets/safe")], false).unwrap();
    let o = fovea(&file, &out, &[]).output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!("another fovea run (pid {})", std::process::id())),
        "{err}"
    );
    assert!(err.contains("--wait"), "{err}");
    assert!(
        !out.join("datasets/safe/simulate").exists(),
        "nothing written"
    );

    let mut waiting = fovea(&file, &out, &["--wait"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(400));
    assert!(
        waiting.try_wait().unwrap().is_none(),
        "it waits for the holder"
    );
    assert!(!out.join("datasets/safe/simulate").exists());
    drop(held);
    let o = waiting.wait_with_output().unwrap();
    assert!(o.status.success());
    assert!(out.join("datasets/safe/render/fovea-stage.json").exists());
}

#[test]
fn runs_with_different_tmpdirs_still_exclude_each_other() {
    let (dir, file, out) = setup("tmpdir", 3, 4);
    // The holder took its guard with this process's TMPDIR; the second run has another.
    let held = fovea::engine::runlock::acquire(&[out.join("datasets/safe")], false).unwrap();
    let other_tmp = dir.join("other-tmp");
    std::fs::create_dir_all(&other_tmp).unwrap();
    let o = fovea(&file, &out, &[])
        .env("TMPDIR", &other_tmp)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "the second run ran: {err}");
    assert!(err.contains("another fovea run"), "{err}");
    assert!(
        !out.join("datasets/safe/simulate").exists(),
        "nothing written"
    );
    drop(held);
}

#[test]
fn a_symlink_planted_at_the_run_lock_is_refused_and_its_target_untouched() {
    let (dir, file, out) = setup("planted", 3, 4);
    std::fs::create_dir_all(out.join("datasets")).unwrap();
    let victim = dir.join("victim.txt");
    std::fs::write(&victim, "not a pid").unwrap();
    std::os::unix::fs::symlink(&victim, out.join("datasets/.safe.fovea-run.lock")).unwrap();
    let o = fovea(&file, &out, &[]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "it ran through the symlink: {err}");
    assert!(err.contains("symbolic link"), "{err}");
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "not a pid");
    assert!(
        !out.join("datasets/safe/simulate").exists(),
        "nothing written"
    );
}

/// Every stage folder that exists is complete (has its manifest), no partial folder looks
/// finished, and the lock file (if any) reads.
fn assert_consistent(dir: &Path, out: &Path) {
    let base = out.join("datasets/safe");
    if let Ok(entries) = std::fs::read_dir(&base) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            if !n.starts_with('.') {
                assert!(
                    e.path().join("fovea-stage.json").exists(),
                    "{n} exists without its manifest"
                );
            }
        }
    }
    fovea::engine::lock::LockFile::read(&dir.join("p.lock.yaml")).unwrap();
}

#[test]
fn a_killed_run_resumes_where_it_stopped() {
    let (dir, file, out) = setup("kill", 10, 20);
    let mut child = fovea(&file, &out, &[])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let sim_manifest = out.join("datasets/safe/simulate/fovea-stage.json");
    let start = Instant::now();
    while !sim_manifest.exists() && start.elapsed() < Duration::from_secs(120) {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let _ = child.kill(); // SIGKILL: no clean-up code runs
    let _ = child.wait();
    assert_consistent(&dir, &out);
    let rendered = out.join("datasets/safe/render/fovea-stage.json").exists();

    let again = run_ok(&file, &out);
    assert!(again.contains("simulate: up to date"), "{again}");
    if rendered {
        assert!(again.contains("render: up to date"), "{again}");
    } else {
        assert!(again.contains("render (render)"), "{again}");
    }
    assert!(run_ok(&file, &out).contains("render: up to date"));

    // The resumed outputs are those of an uninterrupted run.
    let clean = dir.join("clean");
    run_ok(&file, &clean);
    for stage in ["simulate", "render"] {
        for split in ["train", "val", "test"] {
            let f = format!("datasets/safe/{stage}/{split}.parquet");
            assert!(
                std::fs::read(out.join(&f)).unwrap() == std::fs::read(clean.join(&f)).unwrap(),
                "{f} differs from an uninterrupted run"
            );
        }
    }
}

#[test]
fn finished_stages_are_recognised_when_the_lock_file_was_not_updated() {
    // A kill between a stage's commit and the lock file's update: the manifest's key stands in.
    let (dir, file, out) = setup("nolock", 3, 4);
    run_ok(&file, &out);
    let lock = dir.join("p.lock.yaml");
    let recorded = std::fs::read_to_string(&lock).unwrap();
    std::fs::remove_file(&lock).unwrap();
    let again = run_ok(&file, &out);
    assert!(
        again.contains("simulate: up to date") && again.contains("render: up to date"),
        "{again}"
    );
    assert_eq!(
        std::fs::read_to_string(&lock).unwrap(),
        recorded,
        "lock rebuilt"
    );
}

/// Every file under the stage folders of `out`, with its bytes, hidden names (partial and old
/// folders) included so that a leftover shows up as a difference.
fn tree(out: &Path) -> Vec<(String, Vec<u8>)> {
    fn walk(dir: &Path, rel: &str, acc: &mut Vec<(String, Vec<u8>)>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let name = format!("{rel}/{}", e.file_name().to_string_lossy());
            if e.path().is_dir() {
                walk(&e.path(), &name, acc);
            } else if !name.ends_with("fovea-stage.json") {
                // Manifests record wall times; everything else is deterministic.
                acc.push((name, std::fs::read(e.path()).unwrap()));
            }
        }
    }
    let mut acc = Vec::new();
    walk(&out.join("datasets/safe"), "", &mut acc);
    acc.sort();
    acc
}

#[test]
fn a_commit_killed_at_any_point_of_its_folder_swap_never_blocks_the_next_run() {
    let (_dir, file, out) = setup("swap", 3, 4);
    run_ok(&file, &out);
    let clean = tree(&out);
    // Each point of the swap over an existing folder (`store::StageDir::commit`), then kills
    // at spread-out moments of a forced run: the next run succeeds with the same outputs.
    let points = ["manifest", "old", "new", "remove"];
    for point in points {
        let o = fovea(&file, &out, &["--force"])
            .env(fovea::store::FAULT_ABORT_IN_SWAP, point)
            .output()
            .unwrap();
        assert!(!o.status.success(), "{point}: the hook aborts the run");
        if point != "manifest" {
            let aside = out.join("datasets/safe/.simulate.old");
            assert!(aside.exists(), "{point}: the old folder is aside");
        }
        let again = run_ok(&file, &out);
        assert!(
            again.contains("simulate: up to date") && again.contains("render: up to date"),
            "{point}: {again}"
        );
        assert!(
            tree(&out) == clean,
            "{point}: outputs differ or leftovers remain"
        );
    }
    let start = Instant::now();
    let o = fovea(&file, &out, &["--force"]).output().unwrap();
    assert!(o.status.success());
    let forced = start.elapsed();
    for i in 0..12u32 {
        let mut child = fovea(&file, &out, &["--force"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(forced * i / 12);
        let _ = child.kill(); // SIGKILL: no clean-up code runs
        let _ = child.wait();
        run_ok(&file, &out);
        assert!(
            tree(&out) == clean,
            "kill {i}: outputs differ or leftovers remain"
        );
    }
}

/// `pipeline` with a tiny DQN train stage after the render stage (no checkpoints: a forced
/// stage starts over, so a killed forced run's checkpoints would be nobody's).
fn pipeline_with_train() -> String {
    pipeline_with(
        4,
        10,
        &[
            "stages.train={kind: train, inputs: [simulate, render], episodes: 12, \
           learning_starts: 20, batch_size: 8, target_update_every: 5, eval_every: 2, \
           checkpoint_every: 1000, network: {channels: [4, 8, 8], dense: [16, 8], dropout: 0.5}}",
        ],
    )
}

#[test]
fn forced_render_and_train_killed_at_30_moments_never_block_the_next_run_or_change_outputs() {
    let dir = common::scratch("engine-safety-kill30");
    let file = dir.join("p.yaml");
    std::fs::write(&file, pipeline_with_train()).unwrap();
    let out = dir.join("out");
    run_ok(&file, &out);
    let clean = tree(&out);
    assert!(
        clean.iter().any(|(n, _)| n.starts_with("/train/")),
        "the train stage wrote its folder"
    );
    let force = |stage: &str| format!("--force={stage}");
    // How long each forced stage's run takes uninterrupted, to spread the kills over it.
    let mut took = Vec::new();
    for stage in ["render", "train"] {
        let start = Instant::now();
        let o = fovea(&file, &out, &[&force(stage)]).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        took.push((stage, start.elapsed()));
        assert!(tree(&out) == clean, "forced {stage}: outputs differ");
    }
    let budget = Instant::now();
    let mut interrupted = 0;
    for i in 0..30u32 {
        let (stage, d) = took[i as usize % 2];
        // Moments spread over the run by the golden-ratio sequence (deterministic, no clock).
        let at = d.mul_f64((0.5 + f64::from(i / 2) * 0.618_033_988_75).fract());
        let mut child = fovea(&file, &out, &[&force(stage)])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(at);
        if child.try_wait().unwrap().is_none() {
            interrupted += 1;
        }
        let _ = child.kill(); // SIGKILL: no clean-up code runs
        let _ = child.wait();
        let again = run_ok(&file, &out);
        assert!(
            again.contains("render: up to date") && again.contains("train: up to date"),
            "kill {i} ({stage} at {at:?}): {again}"
        );
        assert!(
            tree(&out) == clean,
            "kill {i} ({stage} at {at:?}): outputs differ from an uninterrupted run's or \
             leftovers remain"
        );
        assert!(
            budget.elapsed() < Duration::from_secs(180),
            "the kills ran past their bound"
        );
    }
    // The moments fall inside the runs: most kills stop a run that was still going.
    assert!(
        interrupted >= 20,
        "only {interrupted} of 30 kills hit a running run ({took:?})"
    );
    eprintln!("{interrupted} of 30 kills interrupted a run ({took:?})");
}
