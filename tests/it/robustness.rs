//! The robustness benchmark's evaluation (issue 23): held-out conditions applied at evaluation
//! only, every policy on the same scenes under each level, and the `robustness` block of
//! `metrics.json` recomputed from `predictions.parquet` and `robustness.parquet` by pandas.

use crate::common;

use std::process::Command;

/// Recomputes each level's open-loop strict and near-optimal accuracies (nominal and shifted)
/// from the rows and prints them as JSON: `{condition: [{policy: {accuracy: [nominal,
/// shifted], near_optimal_accuracy: [...]}}]}` (argv[3] + argv[4]: epsilon plus the oracle's
/// tie tolerance, mm).
const RECOMPUTE: &str = r#"
import json, sys
import pandas as pd
nominal = pd.read_parquet(sys.argv[1])
levels = pd.read_parquet(sys.argv[2])
eps = float(sys.argv[3]) + float(sys.argv[4])
def figures(rows):
    out = {}
    for policy, g in rows.groupby("policy"):
        open_ = g[g["mode"] == "open_loop"]
        if len(open_):
            out[policy] = {
                "accuracy": float((open_["action"] == open_["label"]).mean()),
                "near_optimal_accuracy": float((open_["regret_mm"] <= eps).mean()),
            }
    return out
base = figures(nominal)
result = {}
for (condition, severity), g in levels.groupby(["condition", "severity"]):
    shifted = figures(g)
    result.setdefault(condition, []).append({
        p: {k: [base[p][k], shifted[p][k]] for k in base[p]} for p in base})
print(json.dumps(result))
"#;

#[test]
fn conditions_shift_only_the_evaluation_and_recompute_from_the_rows() {
    let dir = common::scratch("robustness");
    let out = dir.join("out");
    let (plain, shifted) = (dir.join("plain.yaml"), dir.join("shifted.yaml"));
    std::fs::write(&plain, common::tiny("evtiny", &["name=robust"])).unwrap();
    // evtiny renders with the default noise range, [1, 4]: `same` repeats it, so it changes
    // nothing; `noise` has two levels.
    let conditions = "stages.evaluate.conditions={same: [{render.optics.noise_sigma: [1.0, 4.0]}], \
         noise: [{render.optics.noise_sigma: [12.0, 14.0]}, {render.optics.noise_sigma: [30.0, 40.0], render.lighting.intensity: [0.3, 0.4]}]}";
    let report = "stages.report={kind: report, inputs: [evaluate]}";
    std::fs::write(
        &shifted,
        common::tiny("evtiny", &["name=robust", conditions, report]),
    )
    .unwrap();
    common::run(&plain, &out);
    let nominal_metrics = std::fs::read(out.join("datasets/robust/evaluate/metrics.json")).unwrap();
    let second = common::run(&shifted, &out);
    // Conditions are the evaluate stage's alone: nothing upstream reruns.
    for stage in ["simulate", "render", "dqn", "tab"] {
        assert!(second.contains(&format!("{stage}: up to date")), "{second}");
    }
    let dir_of = out.join("datasets/robust/evaluate");
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir_of.join("metrics.json")).unwrap()).unwrap();
    let nominal: serde_json::Value = serde_json::from_slice(&nominal_metrics).unwrap();
    // The nominal figures do not move.
    assert_eq!(m["policies"], nominal["policies"]);
    assert_eq!(m["open_loop"], nominal["open_loop"]);
    let r = &m["robustness"];
    assert_eq!(r["noise"].as_array().unwrap().len(), 2);
    assert_eq!(r["noise"][1]["severity"], 2);
    // A level that changes nothing changes no figure, to the last digit.
    for (policy, figures) in r["same"][0]["policies"].as_object().unwrap() {
        for (key, f) in figures.as_object().unwrap() {
            if !f["nominal"].is_null() {
                assert_eq!(f["change"], 0.0, "{policy} {key}: {f}");
            }
        }
    }
    // Heavy noise in dim light costs the pixel-reading servo open-loop accuracy and centring;
    // the oracle, which reads the state, is untouched; only the servo has detector figures.
    let servo = &r["noise"][1]["policies"]["servo"];
    assert!(
        servo["accuracy"]["change"].as_f64().unwrap() < 0.0,
        "{servo}"
    );
    assert!(
        servo["centring_error_mm_mean"]["change"].as_f64().unwrap() > 0.0,
        "{servo}"
    );
    assert!(servo.get("servo_located_fraction").is_some(), "{servo}");
    let oracle = &r["noise"][1]["policies"]["oracle"];
    assert_eq!(oracle["accuracy"]["change"], 0.0, "{oracle}");
    assert!(oracle.get("servo_located_fraction").is_none(), "{oracle}");

    // A sample frame per level beside the nominal one: the nominal is the render stage's own
    // frame (the first held-out episode's middle one), the noisier level another image; the
    // report shows them side by side.
    let sample = |c: &str, k: u32| std::fs::read(dir_of.join(format!("condition-{c}-{k}.png")));
    let nominal_png = sample("noise", 0).unwrap();
    assert_eq!(sample("same", 0).unwrap(), nominal_png);
    assert_ne!(sample("noise", 2).unwrap(), nominal_png);
    assert!(sample("noise", 3).is_err(), "two levels");
    let (test, _) =
        fovea::dataset::read_frames(&out.join("datasets/robust/render/test.parquet")).unwrap();
    let first: Vec<_> = test
        .iter()
        .filter(|f| f.state.episode == test[0].state.episode)
        .collect();
    assert_eq!(first[first.len() / 2].png, nominal_png);
    let md = std::fs::read_to_string(out.join("reports/robust/report.md")).unwrap();
    assert!(md.contains("Sample frames: noise"), "{md}");
    assert!(out
        .join("reports/robust/figures/robustness_noise_frames.png")
        .is_file());

    // pandas, reading the rows, gets the same figures.
    let script = dir.join("recompute.py");
    std::fs::write(&script, RECOMPUTE).unwrap();
    let py = Command::new(common::python())
        .arg(&script)
        .arg(dir_of.join("predictions.parquet"))
        .arg(dir_of.join("robustness.parquet"))
        // evtiny's near_optimal_epsilon_mm is the default, 0.01; the oracle's tie tolerance is
        // 1 nm, summed in the same order as evaluation::regret does.
        .args(["0.01", "1e-6"])
        .output()
        .unwrap();
    assert!(
        py.status.success(),
        "{}",
        String::from_utf8_lossy(&py.stderr)
    );
    let theirs: serde_json::Value = serde_json::from_slice(&py.stdout).unwrap();
    for (condition, levels) in theirs.as_object().unwrap() {
        for (i, level) in levels.as_array().unwrap().iter().enumerate() {
            for (policy, figures) in level.as_object().unwrap() {
                for (key, pair) in figures.as_object().unwrap() {
                    let ours = &r[condition][i]["policies"][policy][key];
                    for (j, side) in ["nominal", "shifted"].into_iter().enumerate() {
                        let (a, b) = (&pair[j], &ours[side]);
                        match (a.as_f64(), b.as_f64()) {
                            (Some(a), Some(b)) => assert!(
                                (a - b).abs() < 1e-9,
                                "{condition}[{i}] {policy} {key} {side}: {a} vs {b}"
                            ),
                            _ => assert!(a.is_null() && b.is_null(), "{condition} {policy} {key}"),
                        }
                    }
                }
            }
        }
    }
}
