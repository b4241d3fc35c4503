//! The training seed (issue 22): a `matrix:` over `training_seed` trains the same learners on the
//! same datasets and scenes, differing only in the learners' own draws; a training seed equal
//! to the pipeline seed is the run without one.

use crate::common;

use std::path::Path;
use std::process::Command;

#[test]
fn training_seeds_share_the_scenes_and_differ_only_in_learning() {
    let dir = common::scratch("training-seeds");
    let (plain, sweep) = (dir.join("seeds.yaml"), dir.join("sweep.yaml"));
    // evtiny's pipeline seed is 4.
    std::fs::write(&plain, common::tiny("evtiny", &["name=seeds"])).unwrap();
    let matrix = [
        "name=seeds",
        "matrix={training_seed: [4, 5]}",
        "stages.report={kind: report, inputs: [evaluate]}",
    ];
    std::fs::write(&sweep, common::tiny("evtiny", &matrix)).unwrap();
    let out = dir.join("out");
    common::run(&plain, &out);
    let swept = common::run(&sweep, &out);
    let file = |variant: &str, path: &str| {
        std::fs::read(out.join(format!("datasets/{variant}/{path}")))
            .unwrap_or_else(|e| panic!("{variant}/{path}: {e}"))
    };
    let (four, five) = ("seeds-training_seed_4", "seeds-training_seed_5");
    // The datasets do not depend on the training seed: made once, linked into the other.
    for stage in ["simulate", "render"] {
        let line = format!("{five}/{stage}: not run before; identical to {four}/{stage}: linked");
        assert!(swept.contains(&line), "{line}\n{swept}");
    }
    // ... and the same rows as the run without a training seed (the files differ only in the
    // pipeline name in their metadata).
    let states = |variant: &str| {
        let path = out.join(format!("datasets/{variant}/simulate/train.parquet"));
        fovea::dataset::read_states(&path).unwrap().0
    };
    assert_eq!(states("seeds"), states(four));
    // The learners' draws do.
    assert_ne!(
        file(four, "dqn/model.safetensors"),
        file(five, "dqn/model.safetensors")
    );
    assert_ne!(
        file(four, "tab/episodes.csv"),
        file(five, "tab/episodes.csv")
    );
    // The pipeline seed as the training seed is the run without one, to the byte.
    for path in ["dqn/model.safetensors", "dqn/eval.csv", "tab/q_table.json"] {
        assert_eq!(file("seeds", path), file(four, path), "{path}");
    }
    // Every variant is scored on the same test scenes.
    let metrics = |v: &str| -> serde_json::Value {
        serde_json::from_slice(&file(v, "evaluate/metrics.json")).unwrap()
    };
    assert_eq!(metrics(four)["test_scenes"], metrics(five)["test_scenes"]);
    assert_eq!(metrics("seeds")["policies"], metrics(four)["policies"]);
    seeds_aggregate_is_written_and_published(&dir, &sweep, &out, &swept, [four, five]);
}

/// `fovea --quiet run FILE --out OUT --variant NAME`, to be run.
fn run_variant(file: &Path, out: &Path, name: &str) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fovea"));
    c.args(["--quiet", "run"])
        .arg(file)
        .arg("--out")
        .arg(out)
        .args(["--variant", name]);
    c
}

/// The sweep's end wrote the seeds aggregate, and `fovea publish` copies it with every
/// variant's files (the same bytes), the page drawn again from the copy.
fn seeds_aggregate_is_written_and_published(
    dir: &Path,
    sweep: &Path,
    out: &Path,
    swept: &str,
    variants: [&str; 2],
) {
    assert!(swept.contains("seeds aggregate -> "), "{swept}");
    let seeds_dir = out.join("sweeps/seeds/seeds");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(seeds_dir.join("seeds.json")).unwrap()).unwrap();
    let runs = summary["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2);
    assert_eq!(runs[1]["training_seed"], 5);
    let dqn = &summary["metrics"]["strict_accuracy"]["policies"]["dqn"];
    assert_eq!(dqn["trained"], true);
    assert_eq!(dqn["runs"]["seeds"], 2);
    let servo = &summary["metrics"]["centring_error_mm"]["policies"]["servo"];
    assert_eq!(servo["trained"], false, "the servo is not trained");
    let md = std::fs::read_to_string(seeds_dir.join("seeds.md")).unwrap();
    assert!(md.contains("training seeds 4, 5"), "{md}");
    assert!(seeds_dir
        .join("figures/seeds_profile_strict_accuracy.png")
        .is_file());
    let dest = dir.join("published");
    let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args(["--quiet", "publish"])
        .arg(sweep)
        .arg("--out")
        .arg(out)
        .arg("--dest")
        .arg(&dest)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let published = dest.join("seeds");
    for v in variants {
        let copied = std::fs::read(published.join(format!("seeds/{v}/metrics.json"))).unwrap();
        let made = std::fs::read(out.join(format!("datasets/{v}/evaluate/metrics.json"))).unwrap();
        assert_eq!(copied, made, "{v}");
        assert!(published
            .join(format!("seeds/{v}/predictions.parquet"))
            .is_file());
        let run: serde_json::Value = serde_json::from_slice(
            &std::fs::read(published.join(format!("seeds/{v}/run.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(
            run["test_openings"].as_array().unwrap().len(),
            1,
            "{v}: {run}"
        );
    }
    assert_eq!(
        std::fs::read(published.join("seeds.json")).unwrap(),
        std::fs::read(seeds_dir.join("seeds.json")).unwrap()
    );
    assert_eq!(
        std::fs::read_to_string(published.join("seeds.md")).unwrap(),
        md
    );
    let page = std::fs::read_to_string(dir.join("published.md")).unwrap();
    assert!(page.contains("## seeds: 2 training seeds"), "{page}");
    // Recomputed outside fovea (numpy, scipy, scikit-learn) from the published files.
    let o = Command::new(common::python())
        .arg(common::repo_root().join("scripts/check-seeds.py"))
        .arg(&published)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let checked: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert!(checked["checked"].as_u64().unwrap() > 50, "{checked}");
}

/// `fovea run --variant NAME` runs one variant of a sweep; a later variant links the datasets
/// an earlier one made (the lock file records them), as one run of the whole sweep does; the
/// whole sweep afterwards finds every stage up to date and writes the seeds aggregate; an
/// unknown name is refused, listing the variants.
#[test]
fn variants_run_one_at_a_time_link_and_aggregate() {
    let dir = common::scratch("training-seeds-variants");
    let sweep = dir.join("sweep.yaml");
    let matrix = ["name=one", "matrix={training_seed: [4, 5]}"];
    std::fs::write(&sweep, common::tiny("evtiny", &matrix)).unwrap();
    let out = dir.join("out");
    let variant = |name: &str| run_variant(&sweep, &out, name).output().unwrap();
    let o = variant("one-training_seed_4");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = variant("one-training_seed_5");
    let second = String::from_utf8_lossy(&o.stdout);
    for stage in ["simulate", "render"] {
        let line = format!("identical to datasets/one-training_seed_4/{stage}: linked");
        assert!(second.contains(&line), "{line}\n{second}");
    }
    assert!(
        !second.contains("dqn: not run before; identical"),
        "{second}"
    );
    let o = variant("one-training_seed_6");
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("no variant one-training_seed_6; its variants: one-training_seed_4, one-training_seed_5"),
        "{err}"
    );
    let all = common::run(&sweep, &out);
    assert_eq!(all.matches(": up to date").count(), 10, "{all}");
    assert!(out.join("sweeps/one/seeds/seeds.json").is_file(), "{all}");
}

/// Two variants of one sweep run at once (two `fovea run --variant` processes, as two cluster
/// jobs would): neither refuses the other, and the shared lock file ends with both variants'
/// entries, so a run of the whole sweep finds every stage up to date.
#[test]
fn two_variants_run_at_once_and_keep_both_lock_entries() {
    let dir = common::scratch("training-seeds-parallel");
    let sweep = dir.join("par.yaml");
    let matrix = ["name=par", "matrix={training_seed: [4, 5]}", "threads=1"];
    std::fs::write(&sweep, common::tiny("evtiny", &matrix)).unwrap();
    let out = dir.join("out");
    let start = |name: &str| {
        run_variant(&sweep, &out, name)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (start("par-training_seed_4"), start("par-training_seed_5"));
    for child in [a, b] {
        let o = child.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let lock = std::fs::read_to_string(dir.join("par.lock.yaml")).unwrap();
    for v in ["par-training_seed_4", "par-training_seed_5"] {
        assert!(lock.contains(&format!("  {v}:")), "{v}\n{lock}");
    }
    let all = common::run(&sweep, &out);
    assert_eq!(all.matches(": up to date").count(), 10, "{all}");
}
