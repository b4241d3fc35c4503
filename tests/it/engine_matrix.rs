//! A `matrix:` block: every combination runs as its own variant with its own outputs and lock
//! entries, independent variants in parallel, and a comparison table ends the run.

use crate::common;

use std::process::Command;

/// The evaluate fixture's DQN alone (4-channel layers, evaluated every two episodes), swept
/// over two seeds and two learning rates.
fn pipeline(learning_rates: &str) -> String {
    common::tiny(
        "evtiny",
        &[
            "name=sweep",
            "seed=3",
            "stages.simulate.splits=~",
            "stages.simulate.instrument=~",
            "stages.dqn.eval_every=2",
            "stages.dqn.network={channels: [4, 4, 4], dense: [8, 8], dropout: 0.0}",
            "stages.tab=~",
            "stages.evaluate=~",
            &format!("matrix={{seed: [3, 4], stages.dqn.learning_rate: {learning_rates}}}"),
        ],
    )
}

#[test]
fn variants_have_their_own_outputs_and_a_comparison_table() {
    let dir = common::scratch("engine-matrix");
    let file = dir.join("sweep.yaml");
    std::fs::write(&file, pipeline("[0.001, 0.01]")).unwrap();
    let out = dir.join("out");
    let run = || {
        let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
            .args(["--quiet", "run"])
            .arg(&file)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let first = run();
    let names = [
        "sweep-seed_3-learning_rate_0p001",
        "sweep-seed_3-learning_rate_0p01",
        "sweep-seed_4-learning_rate_0p001",
        "sweep-seed_4-learning_rate_0p01",
    ];
    for (i, n) in names.into_iter().enumerate() {
        assert!(
            first.contains(&format!("{n}/dqn: not run before")),
            "{first}"
        );
        let (_, meta) =
            fovea::dataset::read_states(&out.join(format!("datasets/{n}/simulate/train.parquet")))
                .unwrap();
        // Linked files name the variant that made them.
        assert_eq!(meta.pipeline, names[i - i % 2]);
        assert!(out.join(format!("datasets/{n}/dqn/eval.csv")).exists());
    }
    // Variants that differ only in the learning rate share their dataset stages: made once,
    // then linked (the same files, not a second rendering).
    for stage in ["simulate", "render"] {
        let line = format!(
            "{}/{stage}: not run before; identical to {}/{stage}: linked",
            names[1], names[0]
        );
        assert!(first.contains(&line), "{line}\n{first}");
        use std::os::unix::fs::MetadataExt;
        let ino = |n: &str| {
            std::fs::metadata(out.join(format!("datasets/{n}/{stage}/train.parquet")))
                .unwrap()
                .ino()
        };
        assert_eq!(ino(names[0]), ino(names[1]), "{stage}: hard link");
        assert_ne!(
            ino(names[0]),
            ino(names[2]),
            "{stage}: another seed is made anew"
        );
        let m = fovea::store::Manifest::read(&out.join(format!("datasets/{}/{stage}", names[1])))
            .unwrap();
        assert_eq!(
            m.linked_from.as_deref(),
            Some(format!("datasets/{}/{stage}", names[0]).as_str())
        );
    }
    assert!(!first.contains("dqn: not run before; identical"), "{first}");
    // Seeds differ, so the simulated episodes differ; learning rates do not touch simulate.
    let sim =
        |n: &str| std::fs::read(out.join(format!("datasets/{n}/simulate/train.parquet"))).unwrap();
    let (_, a) = fovea::dataset::read_states(
        &out.join(format!("datasets/{}/simulate/train.parquet", names[0])),
    )
    .unwrap();
    let (_, c) = fovea::dataset::read_states(
        &out.join(format!("datasets/{}/simulate/train.parquet", names[2])),
    )
    .unwrap();
    assert_ne!(a.seed, c.seed);
    assert_ne!(sim(names[0]), sim(names[2]));

    // The table: one row per variant, its values, and the figures its stages wrote.
    let csv = std::fs::read_to_string(out.join("sweeps/sweep/matrix.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(
        &header[..3],
        ["variant", "seed", "stages.dqn.learning_rate"]
    );
    let acc = header
        .iter()
        .position(|h| *h == "dqn.val.accuracy_vs_oracle")
        .unwrap_or_else(|| panic!("no accuracy column: {header:?}"));
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 4);
    for (row, n) in rows.iter().zip(names) {
        assert_eq!(row[0], n);
        // The figure is the last val row of that variant's own eval.csv.
        let eval = std::fs::read_to_string(out.join(format!("datasets/{n}/dqn/eval.csv"))).unwrap();
        let last_val = eval.lines().rfind(|l| l.contains(",val,")).unwrap();
        assert_eq!(row[acc], last_val.split(',').nth(2).unwrap());
    }
    assert!(first.contains("variant"), "table printed: {first}");

    // A second run: every stage of every variant is up to date.
    let second = run();
    assert_eq!(second.matches(": up to date").count(), 12, "{second}");
    let lock = std::fs::read_to_string(dir.join("sweep.lock.yaml")).unwrap();
    for n in names {
        assert!(lock.contains(&format!("  {n}:")), "{lock}");
    }

    // The sweep's table is its own, not in the report folder of the pipeline of the same name
    // run without a matrix (which it used to block: "holds files fovea did not write").
    assert!(!out.join("reports/sweep").exists());
    let plain = dir.join("plain.yaml");
    let text = common::tiny(
        "evtiny",
        &[
            "name=sweep",
            "stages.report={kind: report, inputs: [evaluate]}",
        ],
    );
    std::fs::write(&plain, text).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args(["--quiet", "run"])
        .arg(&plain)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.join("reports/sweep/report.md").is_file());
    assert!(
        out.join("sweeps/sweep/matrix.csv").is_file(),
        "the table stays"
    );
}

#[test]
fn a_bad_matrix_is_reported_before_any_work() {
    let dir = common::scratch("engine-matrix-bad");
    let file = dir.join("bad.yaml");
    let bad = pipeline("[0.001, fast]");
    std::fs::write(&file, &bad).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args(["--quiet", "run"])
        .arg(&file)
        .arg("--out")
        .arg(dir.join("out"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!(
            "{}:{}: matrix.stages.dqn.learning_rate[1]: stages.dqn.learning_rate: expected",
            file.display(),
            common::position_of(&bad, "fast")
        )),
        "{err}"
    );
    assert!(!dir.join("out").exists());
}
