//! Test-set classification from the evaluate stage's `metrics.json`: the confusion matrix
//! (paper Fig. 10), the metric bars of every policy beside the paper's reported values (11),
//! the ROC curves (15), and the tables: every policy and metric with its interval, and the
//! paper's figures beside ours.

use super::super::doc::Block;
use super::super::metrics::{self, Classification, Metrics};
use super::super::plot::{self, Axes, HeatPanel, Series};
use super::super::ReportError;
use super::{figure, missing};
use serde_json::Value as Json;

/// The paper's reported test figures (Rajan & Vennila 2024, section 4 and Fig. 11; AUC from
/// Fig. 15): metric key, name, value.
pub(crate) const PAPER: [(&str, &str, f64); 5] = [
    ("accuracy", "accuracy", 0.95),
    ("precision_macro", "precision", 0.97),
    ("recall_macro", "recall", 0.96),
    ("f1_macro", "F1", 0.96),
    ("auc_macro", "AUC", 0.95),
];

fn value(c: &Classification, key: &str) -> Option<f64> {
    match key {
        "accuracy" => c.accuracy,
        "precision_macro" => c.precision_macro,
        "recall_macro" => c.recall_macro,
        "f1_macro" => c.f1_macro,
        "auc_macro" => c.auc_macro,
        _ => None,
    }
}

/// Figs 10, 11 and 15 for the `primary` policy.
pub(crate) fn figures(m: &Metrics, primary: Option<&str>) -> Result<Vec<Block>, ReportError> {
    let mut out = Vec::new();
    const F10: &str = "Fig. 10: confusion matrix";
    const F15: &str = "Fig. 15: ROC curves";
    let closed = primary.and_then(|p| Some((p, m.policies.get(p)?.classification.as_ref()?)));
    match closed {
        Some((p, c)) if !c.confusion.is_empty() => {
            let mut panels = vec![confusion_panel(&format!("{p}, closed loop"), c, &m.actions)];
            if let Some(o) = m.open_loop.get(p).and_then(|o| o.classification.as_ref()) {
                if !o.confusion.is_empty() {
                    panels.push(confusion_panel(
                        &format!("{p}, open loop (test frames)"),
                        o,
                        &m.actions,
                    ));
                }
            }
            let w = 420 * panels.len() as u32;
            out.push(figure(
                "fig10_confusion.png",
                F10,
                format!("Counts of test steps by oracle label (rows) and the action {p} chose (columns); the diagonal is agreement."),
                plot::heatmaps("Confusion matrix", &panels, w.max(460), 440),
            )?);
        }
        _ => out.push(missing(
            F10,
            "metrics.json has no confusion matrix for the policy shown",
        )),
    }
    out.push(bars(m)?);
    match closed {
        Some((p, c)) if c.roc.values().any(Option::is_some) => {
            let mut series: Vec<Series> = m
                .actions
                .iter()
                .filter_map(|a| {
                    let r = c.roc.get(a)?.as_ref()?;
                    let auc = c.per_action.get(a).and_then(|x| x.auc);
                    Some(Series {
                        name: format!("{a} (AUC {})", metrics::show(auc)),
                        points: r.fpr.iter().copied().zip(r.tpr.iter().copied()).collect(),
                    })
                })
                .collect();
            series.push(Series {
                name: "chance".into(),
                points: vec![(0.0, 0.0), (1.0, 1.0)],
            });
            let axes = Axes {
                title: format!("ROC, one action against the rest, {p} (macro AUC {})", metrics::show(c.auc_macro)),
                x: "false positive rate".into(),
                y: "true positive rate".into(),
                y_range: Some((0.0, 1.02)),
                y_names: Vec::new(),
            };
            out.push(figure(
                "fig15_roc.png",
                F15,
                format!("For each action, true against false positive rate as the threshold on {p}'s score for that action sweeps, on the closed-loop test steps; the score is the action's margin over the best other action (its Q-value minus the largest other Q-value; one-hot or uniform scores for the policies without Q-values)."),
                plot::line_chart(&axes, &series, false),
            )?);
        }
        _ => out.push(missing(F15, "metrics.json has no ROC curves for the policy shown (a policy without scores, or AUC undefined)")),
    }
    Ok(out)
}

fn confusion_panel(title: &str, c: &Classification, actions: &[String]) -> HeatPanel {
    HeatPanel {
        title: title.to_string(),
        x: "chosen action".into(),
        y: "oracle label".into(),
        columns: actions.to_vec(),
        rows: actions.to_vec(),
        values: c
            .confusion
            .iter()
            .map(|r| r.iter().map(|v| Some(*v)).collect())
            .collect(),
        annotate: true,
    }
}

/// Fig. 11: the paper's metrics for every policy (closed loop) and the paper's values.
fn bars(m: &Metrics) -> Result<Block, ReportError> {
    let cats: Vec<String> = PAPER.iter().map(|p| p.1.to_string()).collect();
    let mut series: Vec<(String, Vec<Option<f64>>)> = m
        .policies
        .iter()
        .filter_map(|(name, p)| {
            let c = p.classification.as_ref()?;
            Some((name.clone(), PAPER.iter().map(|k| value(c, k.0)).collect()))
        })
        .collect();
    series.push((
        "paper (reported)".into(),
        PAPER.iter().map(|k| Some(k.2)).collect(),
    ));
    let axes = Axes {
        title: "Classification metrics on the test scenes".into(),
        x: String::new(),
        y: "value".into(),
        // Headroom above 1 for the legend, one line per series.
        y_range: Some((0.0, 1.12 + 0.07 * series.len() as f64)),
        y_names: Vec::new(),
    };
    figure(
        "fig11_metrics.png",
        "Fig. 11: performance metrics",
        "Accuracy and macro precision, recall, F1 and AUC of each policy's actions against the oracle label over the closed-loop test steps, beside the values the paper reports.".into(),
        plot::bars(&axes, &cats, &series),
    )
}

/// The baseline table (closed loop) and the open-loop table: every policy, every metric, with
/// the 95% interval where the evaluate stage gave one, and the metric's definition.
pub(crate) fn tables(m: &Metrics, raw: &Json) -> Vec<Block> {
    let flat = metrics::flatten(raw);
    let ints = metrics::integer_keys(raw);
    let mut out = vec![Block::Heading(
        2,
        "Baselines on the held-out test scenes".into(),
    )];
    if let Some(l) = &m.label {
        out.push(Block::Para(format!("Label: {l}")));
    }
    let policies: Vec<&String> = m.policies.keys().collect();
    // Metric rows: `section.key` for every scalar any policy has (per-action detail left out).
    let mut keys: Vec<String> = Vec::new();
    for k in flat.keys() {
        let parts: Vec<&str> = k.splitn(4, '.').collect();
        if let ["policies", _, section, key] = parts.as_slice() {
            if key.contains('.') {
                continue;
            }
            let row = format!("{section}.{key}");
            if !keys.contains(&row) {
                keys.push(row);
            }
        }
    }
    // The paper's metrics first, in its order; then the rest, classification before control.
    let rank = |k: &str| {
        PAPER
            .iter()
            .position(|p| k == format!("classification.{}", p.0))
            .unwrap_or(PAPER.len())
    };
    keys.sort_by_key(|k| (rank(k), !k.starts_with("classification"), k.clone()));
    let mut header = vec!["metric".to_string()];
    header.extend(
        policies
            .iter()
            .map(|p| format!("{p} ({})", m.policies[*p].kind)),
    );
    header.push("definition".into());
    let rows: Vec<Vec<String>> = keys
        .iter()
        .map(|k| {
            let (section, key) = k.split_once('.').unwrap_or(("", k));
            let mut row = vec![k.clone()];
            for p in &policies {
                let full = format!("policies.{p}.{k}");
                let v = flat.get(&full).copied();
                let mut cell = match v {
                    Some(v) => metrics::show_as(v, ints.contains(&full)),
                    None => "-".to_string(),
                };
                if let Some((lo, hi)) = metrics::interval(raw, p, section, key) {
                    cell.push_str(&format!(
                        " [{}, {}]",
                        metrics::show(Some(lo)),
                        metrics::show(Some(hi))
                    ));
                }
                row.push(cell);
            }
            row.push(m.definition(k).unwrap_or("").to_string());
            row
        })
        .collect();
    out.push(Block::Para("Closed loop: each policy drives the microscope on the same test scenes (episode seeds never used in training). Brackets: 95% bootstrap interval over episodes, where computed.".into()));
    out.push(Block::Table { header, rows });
    if !m.open_loop.is_empty() {
        let mut header = vec!["metric".to_string()];
        header.extend(m.open_loop.keys().cloned());
        let mut okeys: Vec<String> = flat
            .keys()
            .filter_map(|k| {
                let parts: Vec<&str> = k.splitn(4, '.').collect();
                match parts.as_slice() {
                    ["open_loop", _, "classification", key] if !key.contains('.') => {
                        Some(key.to_string())
                    }
                    _ => None,
                }
            })
            .collect();
        okeys.sort();
        okeys.dedup();
        let rows = okeys
            .iter()
            .map(|k| {
                let mut row = vec![format!("classification.{k}")];
                for p in m.open_loop.keys() {
                    let full = format!("open_loop.{p}.classification.{k}");
                    row.push(
                        flat.get(&full)
                            .map(|v| metrics::show_as(*v, ints.contains(&full)))
                            .unwrap_or_else(|| "-".into()),
                    );
                }
                row
            })
            .collect();
        out.push(Block::Para("Open loop: the policy's action on each frame of the render stage's test split against its oracle label.".into()));
        out.push(Block::Table { header, rows });
    }
    out
}

/// The paper's reported figures beside ours for the `primary` policy.
pub(crate) fn paper_table(m: &Metrics, primary: Option<&str>) -> Vec<Block> {
    let Some(p) = primary else {
        return vec![missing("Paper comparison", "metrics.json has no policies")];
    };
    let closed = m.policies.get(p).and_then(|x| x.classification.as_ref());
    let open = m.open_loop.get(p).and_then(|x| x.classification.as_ref());
    let rows = PAPER
        .iter()
        .map(|(key, name, paper)| {
            vec![
                name.to_string(),
                metrics::show(Some(*paper)),
                metrics::show(closed.and_then(|c| value(c, key))),
                metrics::show(open.and_then(|c| value(c, key))),
            ]
        })
        .collect();
    vec![
        Block::Heading(2, "The paper's reported figures beside ours".into()),
        Block::Para(format!("Ours: policy {p}; precision, recall, F1 and AUC are macro averages over the actions. The paper does not say how it averaged them, nor on what test set.")),
        Block::Table {
            header: vec!["metric".into(), "paper".into(), format!("{p}, closed loop"), format!("{p}, open loop")],
            rows,
        },
    ]
}

/// The acceptance bar issue 4 sets for the quick preset, checked for the `primary` policy:
/// accuracy, macro precision, recall, F1 and AUC at least 0.95, the marker in view on at least
/// 99% of steps, and a mean centring error within 1.5 times the visual-servo controller's.
pub(crate) fn bar_table(m: &Metrics, raw: &Json, primary: Option<&str>) -> Vec<Block> {
    let Some(p) = primary else {
        return vec![];
    };
    let flat = metrics::flatten(raw);
    let get = |policy: &str, key: &str| {
        flat.get(&format!("policies.{policy}.{key}"))
            .copied()
            .flatten()
    };
    let verdict = |ok: Option<bool>| match ok {
        Some(true) => "yes".to_string(),
        Some(false) => "no".to_string(),
        None => "n/a".to_string(),
    };
    let mut rows = Vec::new();
    for (key, name) in [
        ("classification.accuracy", "accuracy"),
        ("classification.precision_macro", "macro precision"),
        ("classification.recall_macro", "macro recall"),
        ("classification.f1_macro", "macro F1"),
        ("classification.auc_macro", "macro AUC"),
    ] {
        let v = get(p, key);
        rows.push(vec![
            name.to_string(),
            ">= 0.95".into(),
            metrics::show(v),
            verdict(v.map(|v| v >= 0.95)),
        ]);
    }
    let v = get(p, "control.in_view_fraction");
    rows.push(vec![
        "marker in view, share of steps".into(),
        ">= 0.99".into(),
        metrics::show(v),
        verdict(v.map(|v| v >= 0.99)),
    ]);
    let servo = m
        .policies
        .iter()
        .find(|(_, x)| x.kind == "visual_servo")
        .map(|(n, _)| n.as_str());
    let mine = get(p, "control.centring_error_mm_mean");
    match servo.and_then(|s| Some((s, get(s, "control.centring_error_mm_mean")?))) {
        Some((s, theirs)) => rows.push(vec![
            "mean centring error, mm".into(),
            format!(
                "<= 1.5 x {s}'s {} = {}",
                metrics::show(Some(theirs)),
                metrics::show(Some(1.5 * theirs))
            ),
            metrics::show(mine),
            verdict(mine.map(|v| v <= 1.5 * theirs)),
        ]),
        None => rows.push(vec![
            "mean centring error, mm".into(),
            "<= 1.5 x the visual-servo controller's".into(),
            metrics::show(mine),
            "n/a (no visual_servo policy evaluated)".into(),
        ]),
    }
    vec![
        Block::Heading(2, format!("Acceptance bar (issue 4), {p}")),
        Block::Para("The bar the project set for the quick preset, on the held-out test scenes (closed loop).".into()),
        Block::Table {
            header: ["criterion", "required", "measured", "met"].map(String::from).to_vec(),
            rows,
        },
    ]
}

/// Per-action precision, recall, F1, support and AUC of `primary`, closed loop and open loop.
pub(crate) fn per_action_table(m: &Metrics, raw: &Json, primary: Option<&str>) -> Vec<Block> {
    let Some(p) = primary else {
        return vec![];
    };
    let mut out = Vec::new();
    for (mode, root) in [("closed loop", "policies"), ("open loop", "open_loop")] {
        let Some(per) = raw
            .get(root)
            .and_then(|r| r.get(p))
            .and_then(|x| x.get("classification"))
            .and_then(|c| c.get("per_action"))
            .and_then(Json::as_object)
        else {
            continue;
        };
        let cols = ["precision", "recall", "f1", "support", "auc"];
        let mut header = vec!["action".to_string()];
        header.extend(cols.iter().map(|c| c.to_string()));
        let mut names: Vec<&String> = m.actions.iter().filter(|a| per.contains_key(*a)).collect();
        names.extend(per.keys().filter(|k| !m.actions.contains(k)));
        let rows = names
            .into_iter()
            .map(|a| {
                let mut row = vec![a.clone()];
                for c in cols {
                    let v = per[a].get(c);
                    let integer = v.is_some_and(|v| v.is_u64() || v.is_i64());
                    row.push(metrics::show_as(v.and_then(Json::as_f64), integer));
                }
                row
            })
            .collect();
        out.push(Block::Para(format!(
            "Per action, {p}, {mode} (one action against the rest):"
        )));
        out.push(Block::Table { header, rows });
    }
    out
}
