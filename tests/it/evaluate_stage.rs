//! The evaluate stage end to end on a tiny pipeline: simulate -> render -> a tiny DQN and a
//! tabular agent -> evaluate with all five policy kinds. Checks the stable `metrics.json` keys,
//! what the oracle and the random policy must score by construction, `predictions.parquet` as
//! pyarrow reads it (columns, scores summing to 1, metrics recomputed from the rows), that two
//! runs give identical files, and that a bad policy is reported at its line.

use crate::common;

use fovea::engine::run_pipeline;
use fovea::pipeline::parse;
use serde_json::Value;
use std::process::Command;

const SCRIPT: &str = r#"
import json, sys
import pyarrow.parquet as pq
t = pq.read_table(sys.argv[1])
types = {f.name: str(f.type) for f in t.schema}
d = t.to_pydict()
n = len(d["policy"])
sums = [sum(s) for s in d["scores"]]
out = {"types": types, "rows": n,
       "max_sum_error": max(abs(s - 1.0) for s in sums),
       "score_lengths": sorted(set(len(s) for s in d["scores"])),
       "margin_lengths": sorted(set(len(s) for s in d["margins"])),
       "policies": {}}
for p in sorted(set(d["policy"])):
    for mode in ["closed_loop", "open_loop"]:
        idx = [i for i in range(n) if d["policy"][i] == p and d["mode"][i] == mode]
        if not idx:
            continue
        rec = {"frames": len(idx),
               "accuracy": sum(d["label"][i] == d["action"][i] for i in idx) / len(idx),
               "regret_mm_mean": sum(d["regret_mm"][i] for i in idx) / len(idx),
               "regret_mm_max": max(d["regret_mm"][i] for i in idx),
               "regret_is_the_chosen_actions": all(
                   d["regret_mm"][i] == d["action_regrets_mm"][i][d["action"][i]] for i in idx),
               "near_optimal_accuracy": sum(
                   d["regret_mm"][i] <= 0.01 + 1e-6 for i in idx) / len(idx),
               "q_values_null": all(d["q_values"][i] is None for i in idx)}
        if mode == "closed_loop":
            errs = [-d["reward"][i] for i in idx]
            rec["mean_error_after_mm"] = sum(errs) / len(errs)
            rec["terminated"] = sum(bool(d["terminated"][i]) for i in idx)
        out["policies"][p + "/" + mode] = rec
print(json.dumps(out))
"#;

/// Recomputes every ROC curve, AUC and macro P/R/F1 of `metrics.json` with scikit-learn from
/// `predictions.parquet` (labels and margins) and prints the mismatches as JSON.
const SKLEARN: &str = r#"
import json, sys
import numpy as np, pyarrow.parquet as pq
from sklearn.metrics import roc_curve, roc_auc_score, precision_recall_fscore_support
d = pq.read_table(sys.argv[1]).to_pydict()
m = json.load(open(sys.argv[2]))
actions = m["actions"]
bad, checked = [], 0
for mode, root in [("closed_loop", "policies"), ("open_loop", "open_loop")]:
    for p, block in m[root].items():
        c = block["classification"]
        idx = [i for i in range(len(d["policy"])) if d["policy"][i] == p and d["mode"][i] == mode]
        y = np.array([d["label"][i] for i in idx]); a = np.array([d["action"][i] for i in idx])
        s = np.array([d["margins"][i] for i in idx], dtype=np.float64)
        for k, name in enumerate(actions):
            pos = y == k
            roc = c["roc"][name]
            if pos.all() or not pos.any():
                if roc is not None: bad.append([mode, p, name, "roc should be null"])
                continue
            fpr, tpr, _ = roc_curve(pos, s[:, k])
            checked += 1
            if len(fpr) != len(roc["fpr"]) or not (np.allclose(fpr, roc["fpr"]) and np.allclose(tpr, roc["tpr"])):
                bad.append([mode, p, name, list(fpr), roc["fpr"], list(tpr), roc["tpr"]])
            auc = roc_auc_score(pos, s[:, k])
            hard = all(len(set(s[:, j])) <= 2 for j in range(s.shape[1]))
            if hard:
                # One-hot or constant scores: the AUC is withheld, with the reason.
                if c["per_action"][name]["auc"] is not None or "auc_not_applicable" not in c:
                    bad.append([mode, p, name, "auc should be null with a reason"])
                continue
            if abs(auc - c["per_action"][name]["auc"]) > 1e-9:
                bad.append([mode, p, name, "auc", auc, c["per_action"][name]["auc"]])
        pr, rc, f1, _ = precision_recall_fscore_support(y, a, average="macro", zero_division=0)
        for key, v in [("precision_macro", pr), ("recall_macro", rc), ("f1_macro", f1)]:
            if abs(v - c[key]) > 1e-9: bad.append([mode, p, key, v, c[key]])
print(json.dumps({"bad": bad, "checked": checked}))
"#;

fn metrics(root: &std::path::Path) -> (Value, String) {
    let text = std::fs::read_to_string(root.join("datasets/evtiny/evaluate/metrics.json")).unwrap();
    (serde_json::from_str(&text).unwrap(), text)
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9
}

/// A DQN that reads the previous action beside the pixels trains, saves and is evaluated (its
/// network has the extra input weights; closed and open loop both feed it the action before
/// each frame).
#[test]
fn a_dqn_with_the_previous_action_as_an_input_trains_and_is_evaluated() {
    let a = common::scratch("evaluate-previous-action");
    let text = common::tiny("evtiny", &["stages.dqn.network.previous_action=true"]);
    let p = parse(&text, "evtiny.yaml").unwrap();
    run_pipeline(&p, &a, true, false).unwrap();
    let (m, _) = metrics(&a);
    let dqn = &m["policies"]["dqn"]["classification"];
    assert!(dqn["frames"].as_u64().unwrap() > 0, "{dqn}");
    assert!(m["open_loop"]["dqn"]["classification"]["accuracy"].is_number());
    let model = a.join("datasets/evtiny/dqn/model.safetensors");
    let cfg = fovea::agent::NetConfig {
        resolution: 24,
        channels: [4, 8, 8],
        dense: [16, 8],
        actions: 4,
        dropout: 0.5,
        precision: Default::default(),
        dueling: false,
        previous_action: true,
    };
    let (net, _) = fovea::agent::QNet::load(cfg.clone(), &model).unwrap();
    assert_eq!(net.param_count(), cfg.param_count());
    let pixels_only = fovea::agent::NetConfig {
        previous_action: false,
        ..cfg
    };
    assert!(fovea::agent::QNet::load(pixels_only, &model).is_err());
}

#[test]
fn every_policy_is_measured_on_the_same_test_scenes_and_the_files_are_reproducible() {
    let a = common::scratch("evaluate-a");
    let b = common::scratch("evaluate-b");
    let p = parse(&common::tiny("evtiny", &[]), "evtiny.yaml").unwrap();
    run_pipeline(&p, &a, true, false).unwrap();
    run_pipeline(&p, &b, true, false).unwrap();
    let (m, text_a) = metrics(&a);
    let (_, text_b) = metrics(&b);
    assert!(text_a == text_b, "two runs, identical metrics.json");
    let pa = std::fs::read(a.join("datasets/evtiny/evaluate/predictions.parquet")).unwrap();
    let pb = std::fs::read(b.join("datasets/evtiny/evaluate/predictions.parquet")).unwrap();
    assert!(pa == pb, "two runs, identical predictions.parquet");

    assert_eq!(m["test_scenes"]["seed_stream"], "evaluate-scenes");
    assert_eq!(m["actions"].as_array().unwrap().len(), 4);
    let policies = m["policies"].as_object().unwrap();
    assert_eq!(
        policies.keys().collect::<Vec<_>>(),
        ["dqn", "oracle", "random", "servo", "tabular"]
    );
    let defs = m["definitions"].as_object().unwrap();
    for (name, pm) in policies {
        let c = &pm["classification"];
        for key in [
            "accuracy",
            "precision_macro",
            "recall_macro",
            "f1_macro",
            "precision_weighted",
            "recall_weighted",
            "f1_weighted",
        ] {
            let v = c[key].as_f64().unwrap_or_else(|| panic!("{name}: {key}"));
            assert!((0.0..=1.0).contains(&v), "{name}: {key} = {v}");
            assert!(defs.contains_key(key), "{key} is defined");
        }
        assert!(c.get("auc_macro").is_some(), "{name}: auc_macro present");
        let k = &pm["control"];
        for key in [
            "in_view_fraction",
            "within_tolerance_fraction",
            "centring_error_mm_mean",
            "centring_error_mm_p95",
            "centring_error_px_mean",
            "centring_error_px_p95",
            "episodes_lost",
            "retina_contacts",
            "recentre_steps_mean",
        ] {
            assert!(k.get(key).is_some(), "{name}: control.{key}");
            assert!(defs.contains_key(key), "{key} is defined");
        }
        assert_eq!(k["episodes"], 3);
        assert_eq!(k["steps"], 36);
        let fr = k["in_view_fraction"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&fr));
        let ci = k["ci95"]["centring_error_mm_mean"].as_array().unwrap();
        let mean = k["centring_error_mm_mean"].as_f64().unwrap();
        let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
        assert!(
            lo <= hi && lo.is_finite() && hi.is_finite(),
            "{name}: {ci:?}"
        );
        assert!(mean.is_finite());
        // Frames = actions taken.
        assert_eq!(c["frames"], k["steps_played"], "{name}");
        let confusion: u64 = c["confusion"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_u64().unwrap()))
            .sum();
        assert_eq!(Some(confusion), c["frames"].as_u64());
    }
    // The same scenes for every policy: the instrument's quick moves come from the scene's own
    // stream, so policies that kept the marker saw the same ones.
    let kept: Vec<u64> = policies
        .values()
        .filter(|p| p["control"]["episodes_lost"] == 0)
        .map(|p| p["control"]["quick_moves"].as_u64().unwrap())
        .collect();
    assert!(kept.len() >= 2 && kept[0] > 0, "{kept:?}");
    assert!(kept.iter().all(|&n| n == kept[0]), "{kept:?}");
    // By construction: the oracle is its own label; uniform scores rank nothing (AUC 0.5).
    let oracle = &policies["oracle"]["classification"];
    assert_eq!(oracle["accuracy"], 1.0);
    assert_eq!(oracle["f1_macro"], 1.0);
    // Frames with an unambiguous label are a subset, measured the same way.
    for (name, pm) in policies {
        let u = &pm["classification_unambiguous"];
        if u.is_null() {
            continue;
        }
        assert!(
            u["frames"].as_u64() <= pm["classification"]["frames"].as_u64(),
            "{name}"
        );
    }
    let clear = &policies["oracle"]["classification_unambiguous"];
    assert!(clear["frames"].as_u64().unwrap() > 0);
    assert_eq!(clear["accuracy"], 1.0);
    // Constant (random) and one-hot (oracle, servo) scores rank nothing: no AUC, a reason.
    for hard in ["random", "oracle", "servo"] {
        let c = &policies[hard]["classification"];
        assert!(c["auc_macro"].is_null(), "{hard}: {}", c["auc_macro"]);
        assert!(c["auc_not_applicable"]
            .as_str()
            .unwrap()
            .starts_with("not applicable"));
    }
    assert_eq!(policies["oracle"]["kind"], "oracle");
    assert_eq!(policies["servo"]["kind"], "visual_servo");
    // The kinds with Q-values report an AUC from their margins.
    assert!(policies["dqn"]["classification"]["auc_macro"].is_number());
    assert_eq!(m["near_optimal"]["epsilon_mm"], 0.01);
    for (name, pm) in policies {
        // The near-optimal block has every key of the strict one, and credits at least as much.
        let (c, n) = (&pm["classification"], &pm["classification_near_optimal"]);
        let keys = |v: &Value| v.as_object().unwrap().keys().cloned().collect::<Vec<_>>();
        assert_eq!(keys(c), keys(n), "{name}");
        assert!(n["accuracy"].as_f64() >= c["accuracy"].as_f64(), "{name}");
        for key in ["accuracy", "f1_macro", "regret_mm_mean"] {
            let ci = c["ci95"][key]
                .as_array()
                .unwrap_or_else(|| panic!("{name} {key}"));
            let v = c[key].as_f64().unwrap();
            let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
            assert!(
                lo <= v + 1e-12 && v <= hi + 1e-12,
                "{name} {key}: {v} {ci:?}"
            );
        }
        let curve = &pm["near_optimal_accuracy_by_epsilon"];
        let acc: Vec<f64> = curve["accuracy"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert_eq!(acc.len(), curve["epsilon_mm"].as_array().unwrap().len());
        assert!(acc.windows(2).all(|w| w[0] <= w[1]), "{name}: {acc:?}");
        // Over the whole budget, a lost episode can only raise the centring error.
        let k = &pm["control"];
        if k["episodes_lost"] == 0 {
            assert!(close(
                k["centring_error_mm_budget_mean"].as_f64().unwrap(),
                k["centring_error_mm_mean"].as_f64().unwrap()
            ));
        }
    }
    // Each learned policy against each baseline, paired.
    let paired = m["paired_differences"].as_object().unwrap();
    assert_eq!(paired.keys().collect::<Vec<_>>(), ["dqn", "tabular"]);
    let versus = paired["dqn"].as_object().unwrap();
    assert_eq!(
        versus.keys().collect::<Vec<_>>(),
        ["oracle", "random", "servo"]
    );
    let d = &versus["oracle"]["within_tolerance_fraction"];
    let expected = policies["dqn"]["control"]["within_tolerance_fraction"]
        .as_f64()
        .unwrap()
        - policies["oracle"]["control"]["within_tolerance_fraction"]
            .as_f64()
            .unwrap();
    assert!(close(d["difference"].as_f64().unwrap(), expected), "{d}");
    assert_eq!(d["ci95"].as_array().unwrap().len(), 2);
    assert!(versus["servo"]["centring_error_mm_budget_mean"]["ratio"].is_number());

    // Open loop: every test frame of the render stage, for every policy.
    let (test_rows, _) =
        fovea::dataset::read_frames(&a.join("datasets/evtiny/render/test.parquet")).unwrap();
    assert!(!test_rows.is_empty());
    let open = m["open_loop"].as_object().unwrap();
    assert_eq!(open.len(), 5);
    assert_eq!(
        open["dqn"]["classification"]["frames"].as_u64(),
        Some(test_rows.len() as u64)
    );
    assert_eq!(open["oracle"]["classification"]["accuracy"], 1.0);

    // The servo's detector is measured on the test frames with the marker in view, and its law
    // calibrated on the train split's.
    let loc = &m["marker_localisation"];
    let in_view = test_rows.iter().filter(|r| r.state.marker_visible).count();
    assert_eq!(
        loc["frames_in_view"].as_u64(),
        Some(in_view as u64),
        "{loc}"
    );
    assert_eq!(loc["split"], "render/test.parquet");
    let located = loc["located_fraction"].as_f64().unwrap();
    assert!(located > 0.5 && located <= 1.0, "{loc}");
    for key in ["error_px", "centroid_error_px"] {
        let e = &loc[key];
        let f = |q: &str| e[q].as_f64().unwrap();
        assert!(
            f("mean") <= f("max") && f("p50") <= f("p95") && f("p95") <= f("max"),
            "{key}: {e}"
        );
    }
    let cal = &m["servo_calibration"];
    let (train_rows, _) =
        fovea::dataset::read_states(&a.join("datasets/evtiny/render/train.parquet")).unwrap();
    let visible = train_rows.iter().filter(|r| r.marker_visible).count() as u64;
    let fitted = cal["calibration_frames"].as_u64().unwrap();
    assert!(fitted > 0 && fitted <= visible, "{cal} of {visible}");
    assert!(
        cal["residual_mm_rms"].as_f64().unwrap().is_finite(),
        "{cal}"
    );

    // pyarrow reads what a researcher would: the columns, scores summing to 1, and enough to
    // recompute the metrics.
    let script = a.join("read.py");
    std::fs::write(&script, SCRIPT).unwrap();
    let out = Command::new(common::python())
        .arg(&script)
        .arg(a.join("datasets/evtiny/evaluate/predictions.parquet"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let py: Value = serde_json::from_slice(&out.stdout).unwrap();
    let types = &py["types"];
    for (col, ty) in [
        ("mode", "string"),
        ("policy", "string"),
        ("episode", "uint32"),
        ("step", "uint32"),
        ("label", "uint8"),
        ("action", "uint8"),
        ("scores", "list<item: float>"),
        ("q_values", "list<item: float>"),
        ("offset_x_mm", "double"),
        ("offset_v_px", "double"),
        ("centring_error_mm", "double"),
        ("centring_error_px", "double"),
        ("in_view", "bool"),
        ("margins", "list<item: float>"),
        ("regret_mm", "double"),
        ("action_regrets_mm", "list<item: double>"),
        ("reward", "double"),
        ("terminated", "bool"),
    ] {
        assert_eq!(types[col], ty, "column {col}");
    }
    assert!(py["max_sum_error"].as_f64().unwrap() < 1e-5, "{py}");
    assert_eq!(py["score_lengths"], serde_json::json!([4]));
    assert_eq!(py["margin_lengths"], serde_json::json!([4]));
    // scikit-learn agrees on every ROC curve, AUC and macro P/R/F1 (FOVEA_PYTHON's venv has it;
    // `make test` sets it).
    match std::env::var_os("FOVEA_PYTHON") {
        None => eprintln!(
            "skipping the scikit-learn cross-check of ROC, AUC and P/R/F1: FOVEA_PYTHON is not set (make test sets it)"
        ),
        Some(python) => {
            let script = a.join("sklearn_check.py");
            std::fs::write(&script, SKLEARN).unwrap();
            let out = Command::new(python)
                .arg(&script)
                .arg(a.join("datasets/evtiny/evaluate/predictions.parquet"))
                .arg(a.join("datasets/evtiny/evaluate/metrics.json"))
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "{}",
                String::from_utf8_lossy(&out.stderr)
            );
            let check: Value = serde_json::from_slice(&out.stdout).unwrap();
            assert_eq!(check["bad"], serde_json::json!([]), "{check}");
            assert!(check["checked"].as_u64().unwrap() > 10, "{check}");
        }
    }
    // The oracle's label is by definition a best move: no regret, closed or open loop (its
    // label and the regret come from one prediction model).
    for mode in ["closed_loop", "open_loop"] {
        let max = py["policies"][format!("oracle/{mode}")]["regret_mm_max"]
            .as_f64()
            .unwrap();
        assert!(max <= 1e-6, "{mode}: oracle regret {max}");
    }

    let closed_frames: u64 = policies
        .values()
        .map(|p| p["classification"]["frames"].as_u64().unwrap())
        .sum();
    assert_eq!(
        py["rows"].as_u64(),
        Some(closed_frames + 5 * test_rows.len() as u64)
    );
    for (name, pm) in policies {
        let rec = &py["policies"][format!("{name}/closed_loop")];
        let c = &pm["classification"];
        let k = &pm["control"];
        assert_eq!(rec["frames"], c["frames"], "{name}");
        assert!(
            close(
                rec["accuracy"].as_f64().unwrap(),
                c["accuracy"].as_f64().unwrap()
            ),
            "{name}"
        );
        // The control metrics are measured after each action: minus the Eq. 8 reward.
        assert!(
            close(
                rec["mean_error_after_mm"].as_f64().unwrap(),
                k["centring_error_mm_mean"].as_f64().unwrap()
            ),
            "{name}: {rec} vs {k}"
        );
        assert_eq!(rec["terminated"], k["episodes_lost"], "{name}");
        // Regret and the near-optimal block recomputed from the rows.
        assert_eq!(rec["regret_is_the_chosen_actions"], true, "{name}");
        assert!(
            close(
                rec["regret_mm_mean"].as_f64().unwrap(),
                c["regret_mm_mean"].as_f64().unwrap()
            ),
            "{name}"
        );
        assert!(
            close(
                rec["near_optimal_accuracy"].as_f64().unwrap(),
                pm["classification_near_optimal"]["accuracy"]
                    .as_f64()
                    .unwrap()
            ),
            "{name}"
        );
        let has_q = name == "dqn" || name == "tabular";
        assert_eq!(rec["q_values_null"], !has_q, "{name}");
    }
}

#[test]
fn a_policy_mistake_is_reported_at_its_line() {
    let bad = common::tiny("evtiny", &[])
        .replace("random: {kind: random}", "random: {kind: random, gain: 2}");
    let e = parse(&bad, "evtiny.yaml").unwrap_err().to_string();
    assert!(
        e.starts_with("evtiny.yaml:42:36: stages.evaluate.policies.random.gain: "),
        "{e}"
    );
    let bad = common::tiny("evtiny", &[]).replace("model: tab}", "model: tabb}");
    let e = parse(&bad, "evtiny.yaml").unwrap_err().to_string();
    assert!(
        e.contains("stages.evaluate.policies.tabular.model: ")
            && e.contains("not one of this stage's train inputs"),
        "{e}"
    );
    let bad = common::tiny("evtiny", &[]).replace("tolerance_mm: 0.5", "tolerance_mm: -1");
    let e = parse(&bad, "evtiny.yaml").unwrap_err().to_string();
    assert!(
        e.starts_with("evtiny.yaml:36:19: stages.evaluate.tolerance_mm: expected a number > 0"),
        "{e}"
    );
    let bad =
        common::tiny("evtiny", &[]).replace("servo: {kind: visual_servo}", "servo: {kind: servo}");
    let e = parse(&bad, "evtiny.yaml").unwrap_err().to_string();
    assert!(e.contains("stages.evaluate.policies.servo"), "{e}");
}
