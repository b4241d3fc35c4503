//! The sealed test (issue 22): an evaluate stage scores on val scenes and the val split while a
//! pipeline is developed, and every evaluation that opens the test is in the test ledger.

use crate::common;

use std::path::Path;
use std::process::Command;

fn fovea(args: &[&str], file: &Path, out: &Path) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args(["--quiet", "run"])
        .arg(file)
        .arg("--out")
        .arg(out)
        .args(args)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn metrics(out: &Path) -> serde_json::Value {
    let text = std::fs::read(out.join("datasets/sealed/evaluate/metrics.json")).unwrap();
    serde_json::from_slice(&text).unwrap()
}

fn openings(out: &Path) -> Vec<serde_json::Value> {
    match std::fs::read_to_string(out.join("datasets/sealed.test-openings.jsonl")) {
        Ok(t) => t
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => vec![],
        Err(e) => panic!("{e}"),
    }
}

#[test]
fn development_scores_on_val_and_every_test_opening_is_recorded() {
    let dir = common::scratch("sealed-test");
    let (val, test) = (dir.join("val.yaml"), dir.join("sealed.yaml"));
    let on = |split: &str| {
        common::tiny(
            "evtiny",
            &["name=sealed", &format!("stages.evaluate.split={split}")],
        )
    };
    std::fs::write(&val, on("val")).unwrap();
    std::fs::write(&test, common::tiny("evtiny", &["name=sealed"])).unwrap();
    let out = dir.join("out");

    fovea(&[], &val, &out);
    let m = metrics(&out);
    let scenes = &m["test_scenes"];
    assert_eq!(scenes["split"], "val", "{scenes}");
    assert_eq!(scenes["seed_stream"], "val-scenes");
    assert_eq!(scenes["open_loop_split"], "render/val.parquet");
    assert!(openings(&out).is_empty(), "val never opens the test");
    let val_centring = m["policies"]["oracle"].clone();

    // The test: only the evaluate stage (and the report) is stale, and it is recorded.
    let first = fovea(&[], &test, &out);
    for stage in ["simulate", "render", "dqn", "tab"] {
        assert!(first.contains(&format!("{stage}: up to date")), "{first}");
    }
    let m = metrics(&out);
    assert!(
        m["test_scenes"].get("split").is_none(),
        "the test as before"
    );
    assert_eq!(m["test_scenes"]["seed_stream"], "evaluate-scenes");
    assert_eq!(m["test_scenes"]["open_loop_split"], "render/test.parquet");
    assert_ne!(m["policies"]["oracle"], val_centring, "other scenes");
    let o = openings(&out);
    assert_eq!(o.len(), 1, "{o:?}");
    assert_eq!(o[0]["stage"], "evaluate");
    assert_eq!(o[0]["by"], "fovea run");
    assert_eq!(o[0]["episodes"], 3);
    assert_eq!(o[0]["stage_hash"], m["stage_hash"]);

    // An up-to-date evaluate stage opens nothing; a rerun opens the test again.
    fovea(&[], &test, &out);
    assert_eq!(openings(&out).len(), 1);
    fovea(&["--force=evaluate"], &test, &out);
    assert_eq!(openings(&out).len(), 2);
}
