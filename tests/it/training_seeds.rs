//! The training seed (issue 22): a `matrix:` over `training_seed` trains the same learners on the
//! same datasets and scenes, differing only in the learners' own draws; a training seed equal
//! to the pipeline seed is the run without one.

use crate::common;

use std::path::Path;
use std::process::Command;

fn run(file: &Path, out: &Path) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args(["--quiet", "run"])
        .arg(file)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn training_seeds_share_the_scenes_and_differ_only_in_learning() {
    let dir = common::scratch("training-seeds");
    let (plain, sweep) = (dir.join("seeds.yaml"), dir.join("sweep.yaml"));
    // evtiny's pipeline seed is 4.
    std::fs::write(&plain, common::tiny("evtiny", &["name=seeds"])).unwrap();
    let matrix = ["name=seeds", "matrix={training_seed: [4, 5]}"];
    std::fs::write(&sweep, common::tiny("evtiny", &matrix)).unwrap();
    let out = dir.join("out");
    run(&plain, &out);
    let swept = run(&sweep, &out);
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
}
