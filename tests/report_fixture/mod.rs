//! A TEST FIXTURE standing in for the evaluate stage until it lands: runs a tiny pipeline
//! (simulate, render, two train stages) and writes an evaluate stage folder by the evaluate
//! contract (`metrics.json`, `predictions.parquet`, a manifest), derived from the render
//! stage's test frames with made-up policies ("dqn": the oracle label with every 7th frame
//! wrong; "random": a fixed cycle). Its numbers measure nothing; the report tests only check
//! that the report shows what the files hold, decodes, and is reproducible.
#![allow(dead_code)]

use arrow::array::{
    ArrayRef, BooleanArray, Float32Builder, Float64Array, ListBuilder, RecordBatch, StringArray,
    UInt32Array, UInt8Array,
};
use fovea::dataset::read_frames;
use fovea::pipeline::{parse, Pipeline};
use fovea::report::sources::Sources;
use fovea::stage::{run_pipeline, StageContext, StageSummary};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub const PIPELINE: &str = r#"
name: rtiny
seed: 5
threads: 2
stages:
  simulate:
    kind: simulate
    episodes: 8
    steps_per_episode: 10
    splits: {train: 0.5, val: 0.25, test: 0.25}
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
    eval_every: 2
    network: {channels: [4, 4, 4], dense: [8, 8], dropout: 0.0}
  tab:
    kind: train
    inputs: [simulate, render]
    agent: tabular
    episodes: 12
    eval_every: 4
"#;

pub const ACTIONS: usize = 4;

fn softmax(q: &[f32]) -> Vec<f32> {
    let m = q.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = q.iter().map(|v| (v - m).exp()).collect();
    let s: f32 = e.iter().sum();
    e.iter().map(|v| v / s).collect()
}

/// One fixture prediction row.
struct Row {
    mode: &'static str,
    policy: &'static str,
    episode: u32,
    step: u32,
    label: u8,
    action: u8,
    q: Option<Vec<f32>>,
    state: [f64; 6],
    in_view: bool,
    reward: f64,
}

/// Classification metrics of (label, action) pairs, as the contract lays them out.
fn classification(pairs: &[(u8, u8)], names: &[String]) -> serde_json::Value {
    let n = names.len();
    let mut confusion = vec![vec![0u64; n]; n];
    for &(l, a) in pairs {
        confusion[l as usize][a as usize] += 1;
    }
    let total = pairs.len() as f64;
    let correct: u64 = (0..n).map(|i| confusion[i][i]).sum();
    let mut per_action = serde_json::Map::new();
    let mut roc = serde_json::Map::new();
    let (mut p_sum, mut r_sum, mut f_sum) = (0.0, 0.0, 0.0);
    for i in 0..n {
        let tp = confusion[i][i] as f64;
        let predicted: f64 = (0..n).map(|l| confusion[l][i] as f64).sum();
        let support: f64 = confusion[i].iter().sum::<u64>() as f64;
        let p = if predicted > 0.0 { tp / predicted } else { 0.0 };
        let r = if support > 0.0 { tp / support } else { 0.0 };
        let f = if p + r > 0.0 {
            2.0 * p * r / (p + r)
        } else {
            0.0
        };
        p_sum += p;
        r_sum += r;
        f_sum += f;
        let fpr = if total > support {
            (predicted - tp) / (total - support)
        } else {
            0.0
        };
        per_action.insert(names[i].clone(), json!({"precision": p, "recall": r, "f1": f, "support": support, "auc": 0.5 * (1.0 + r - fpr)}));
        roc.insert(
            names[i].clone(),
            json!({"fpr": [0.0, fpr, 1.0], "tpr": [0.0, r, 1.0]}),
        );
    }
    let k = n as f64;
    json!({
        "frames": pairs.len(), "accuracy": correct as f64 / total,
        "precision_macro": p_sum / k, "recall_macro": r_sum / k, "f1_macro": f_sum / k,
        "precision_weighted": p_sum / k, "recall_weighted": r_sum / k, "f1_weighted": f_sum / k,
        "auc_macro": null, "per_action": per_action, "confusion": confusion, "roc": roc
    })
}

/// Writes the fixture evaluate stage into `root/datasets/rtiny/evaluate/`.
pub fn write_evaluate(root: &Path, p: &Pipeline) -> PathBuf {
    let dir = root.join("datasets/rtiny/evaluate");
    std::fs::create_dir_all(&dir).unwrap();
    let (frames, meta) = read_frames(&root.join("datasets/rtiny/render/test.parquet")).unwrap();
    let names = meta.action_names.clone();
    assert_eq!(names.len(), ACTIONS);
    let mut rows = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let s = &f.state;
        let label = s.oracle_action;
        let half = f.resolution as f64 / 2.0;
        let state = [
            s.marker_mm[0] - s.fov_centre_mm[0],
            s.marker_mm[1] - s.fov_centre_mm[1],
            f.pixels.marker_u_px - half,
            f.pixels.marker_v_px - half,
            s.centring_error_mm,
            (f.pixels.marker_u_px - half).hypot(f.pixels.marker_v_px - half),
        ];
        let dqn_action = if i % 7 == 3 {
            (label + 1) % ACTIONS as u8
        } else {
            label
        };
        let q: Vec<f32> = (0..ACTIONS)
            .map(|a| {
                if a as u8 == dqn_action {
                    1.0
                } else {
                    -(a as f32) * 0.1 - state[4] as f32
                }
            })
            .collect();
        for mode in ["closed_loop", "open_loop"] {
            rows.push(Row {
                mode,
                policy: "dqn",
                episode: s.episode,
                step: s.step,
                label,
                action: dqn_action,
                q: Some(q.clone()),
                state,
                in_view: s.marker_visible,
                reward: -s.centring_error_mm,
            });
        }
        rows.push(Row {
            mode: "closed_loop",
            policy: "random",
            episode: s.episode,
            step: s.step,
            label,
            action: ((s.step * 3 + s.episode) % ACTIONS as u32) as u8,
            q: None,
            state,
            in_view: s.marker_visible,
            reward: -s.centring_error_mm,
        });
    }
    let col_f64 = |k: usize| {
        Arc::new(Float64Array::from(
            rows.iter().map(|r| r.state[k]).collect::<Vec<_>>(),
        )) as ArrayRef
    };
    let mut scores = ListBuilder::new(Float32Builder::new());
    let mut qv = ListBuilder::new(Float32Builder::new());
    for r in &rows {
        let sc = match &r.q {
            Some(q) => softmax(q),
            None => vec![1.0 / ACTIONS as f32; ACTIONS],
        };
        scores.values().append_slice(&sc);
        scores.append(true);
        match &r.q {
            Some(q) => {
                qv.values().append_slice(q);
                qv.append(true);
            }
            None => qv.append(false),
        }
    }
    let batch = RecordBatch::try_from_iter(vec![
        (
            "mode",
            Arc::new(StringArray::from(
                rows.iter().map(|r| r.mode).collect::<Vec<_>>(),
            )) as ArrayRef,
        ),
        (
            "policy",
            Arc::new(StringArray::from(
                rows.iter().map(|r| r.policy).collect::<Vec<_>>(),
            )) as ArrayRef,
        ),
        (
            "episode",
            Arc::new(UInt32Array::from(
                rows.iter().map(|r| r.episode).collect::<Vec<_>>(),
            )) as ArrayRef,
        ),
        (
            "step",
            Arc::new(UInt32Array::from(
                rows.iter().map(|r| r.step).collect::<Vec<_>>(),
            )) as ArrayRef,
        ),
        (
            "label",
            Arc::new(UInt8Array::from(
                rows.iter().map(|r| r.label).collect::<Vec<_>>(),
            )) as ArrayRef,
        ),
        (
            "action",
            Arc::new(UInt8Array::from(
                rows.iter().map(|r| r.action).collect::<Vec<_>>(),
            )) as ArrayRef,
        ),
        ("scores", Arc::new(scores.finish()) as ArrayRef),
        ("q_values", Arc::new(qv.finish()) as ArrayRef),
        ("offset_x_mm", col_f64(0)),
        ("offset_y_mm", col_f64(1)),
        ("offset_u_px", col_f64(2)),
        ("offset_v_px", col_f64(3)),
        ("centring_error_mm", col_f64(4)),
        ("centring_error_px", col_f64(5)),
        (
            "in_view",
            Arc::new(BooleanArray::from(
                rows.iter().map(|r| r.in_view).collect::<Vec<_>>(),
            )) as ArrayRef,
        ),
        (
            "reward",
            Arc::new(Float64Array::from(
                rows.iter().map(|r| r.reward).collect::<Vec<_>>(),
            )) as ArrayRef,
        ),
    ])
    .unwrap();
    let file = std::fs::File::create(dir.join("predictions.parquet")).unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(file, batch.schema(), None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();

    let pairs = |mode: &str, policy: &str| -> Vec<(u8, u8)> {
        rows.iter()
            .filter(|r| r.mode == mode && r.policy == policy)
            .map(|r| (r.label, r.action))
            .collect()
    };
    let in_view = rows
        .iter()
        .filter(|r| r.policy == "dqn" && r.mode == "closed_loop")
        .filter(|r| r.in_view)
        .count() as f64
        / frames.len() as f64;
    let metrics = json!({
        "fovea_version": env!("CARGO_PKG_VERSION"), "pipeline": "rtiny", "stage": "evaluate",
        "config_hash": p.config_hash(), "stage_hash": "fixture", "seed": p.config.seed,
        "actions": names,
        "label": "FIXTURE: the oracle action, the move that brings the marker closest to the field-of-view centre.",
        "definitions": {"accuracy": "FIXTURE: share of steps whose chosen action equals the label.",
                        "in_view_fraction": "FIXTURE: share of steps with the marker inside the field stop."},
        "test_scenes": {"episodes": 2, "steps_per_episode": 10, "seed_stream": "evaluate-scenes"},
        "policies": {
            "dqn": {"kind": "dqn", "classification": classification(&pairs("closed_loop", "dqn"), &names),
                    "control": {"steps": frames.len(), "episodes": 2, "in_view_fraction": in_view,
                                "centring_error_mm_mean": 0.42, "recentre_steps_mean": null,
                                "ci95": {"in_view_fraction": [in_view * 0.9, in_view.min(1.0)], "centring_error_mm_mean": [0.3, 0.5]}}},
            "random": {"kind": "random", "classification": classification(&pairs("closed_loop", "random"), &names),
                       "control": {"steps": frames.len(), "episodes": 2, "in_view_fraction": 0.5, "centring_error_mm_mean": 1.7}}
        },
        "open_loop": {"dqn": {"classification": classification(&pairs("open_loop", "dqn"), &names)}}
    });
    std::fs::write(
        dir.join("metrics.json"),
        serde_json::to_string_pretty(&metrics).unwrap(),
    )
    .unwrap();
    let manifest = json!({"pipeline": "rtiny", "stage": "evaluate", "kind": "evaluate", "config_hash": p.config_hash(),
        "stage_hash": "fixture", "fovea_version": env!("CARGO_PKG_VERSION"),
        "files": [["metrics.json", std::fs::metadata(dir.join("metrics.json")).unwrap().len()],
                  ["predictions.parquet", std::fs::metadata(dir.join("predictions.parquet")).unwrap().len()]],
        "rows": rows.len(), "wall_s": 0.0});
    std::fs::write(
        dir.join("fovea-stage.json"),
        serde_json::to_string_pretty(&manifest).unwrap(),
    )
    .unwrap();
    dir
}

/// The report's sources with the fixture evaluate stage reading both train stages and render.
pub fn sources(root: &Path, p: &Pipeline) -> Sources {
    let mut stages: Vec<(String, String, Vec<String>)> = p
        .order
        .iter()
        .map(|n| {
            let s = p.stage(n).unwrap();
            (n.clone(), s.kind().to_string(), s.inputs().to_vec())
        })
        .collect();
    stages.push((
        "evaluate".into(),
        "evaluate".into(),
        vec!["dqn".into(), "tab".into(), "render".into()],
    ));
    let base = root.join("datasets/rtiny");
    Sources::from_graph(&stages, &["evaluate".to_string()], |n| base.join(n)).unwrap()
}

pub fn pipeline() -> Pipeline {
    parse(PIPELINE, "rtiny.yaml").unwrap()
}

/// Runs the tiny pipeline and the fixture under `root`, then the report stage.
pub fn make_report(root: &Path, p: &Pipeline) -> Result<StageSummary, fovea::stage::StageError> {
    run_pipeline(p, root, true, false).unwrap();
    write_evaluate(root, p);
    report_only(root, p, false)
}

/// Runs only the report stage over what is under `root`.
pub fn report_only(
    root: &Path,
    p: &Pipeline,
    force: bool,
) -> Result<StageSummary, fovea::stage::StageError> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let ctx = StageContext {
        pipeline: p,
        root: root.to_path_buf(),
        quiet: true,
        force,
        pool: &pool,
        key: None,
        shard: None,
    };
    let cfg: fovea::pipeline::config::ReportConfig =
        serde_yaml::from_str("{inputs: [evaluate], sample_frames: 6}").unwrap();
    fovea::stage::report::run_with(&ctx, "report", &cfg, &sources(root, p))
}
