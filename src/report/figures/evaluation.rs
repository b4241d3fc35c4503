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
/// Fig. 15): metric key, name, value. Its F1 is 96% in the abstract and 96.5% in section 4;
/// the larger is shown. The report and the results page both read this one table.
pub(crate) const PAPER: [(&str, &str, f64); 5] = [
    ("accuracy", "accuracy", 0.95),
    ("precision_macro", "precision", 0.97),
    ("recall_macro", "recall", 0.96),
    ("f1_macro", "F1", 0.965),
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

/// How the macro and weighted means average, for the report's definitions.
pub(crate) const AVERAGING: &str = "precision, recall and F1 are computed per action, one action against the rest; macro means are unweighted over the actions that occur as a label or a choice, weighted means weight each action by its support (frames labelled with it); AUC is per action, one against the rest, ranked by the action's margin (its Q-value minus the best other action's), and auc_macro averages the defined ones. Intervals are 95% percentile-bootstrap intervals resampling whole episodes.";

/// Figs 10 and 15 for the `primary` policy.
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
pub(crate) fn bars(m: &Metrics) -> Result<Block, ReportError> {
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
    let mut out = vec![Block::Heading(2, "All metrics".into())];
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

/// The project's goal for its DQN, checked for the `primary` policy on the held-out test
/// scenes: the paper's figures beaten (strict accuracy at least 0.96, macro precision, recall
/// and F1 at least the paper's 0.97 / 0.96 / 0.96, macro AUC at least 0.99), near-optimal
/// accuracy and macro F1 at least 0.98, open-loop accuracy within 0.02 of the supervised
/// policy's, a centring error (whole budget) at most 1.05 times the oracle's, no episode lost
/// and the marker in view on at least 99.9% of steps.
pub(crate) fn bar_table(m: &Metrics, raw: &Json, primary: Option<&str>) -> Vec<Block> {
    let Some(p) = primary else {
        return vec![];
    };
    let flat = metrics::flatten(raw);
    let get = |root: &str, policy: &str, key: &str| {
        flat.get(&format!("{root}.{policy}.{key}"))
            .copied()
            .flatten()
    };
    let verdict = |ok: Option<bool>| match ok {
        Some(true) => "yes".to_string(),
        Some(false) => "no".to_string(),
        None => "n/a".to_string(),
    };
    let mut rows = Vec::new();
    let mut at_least = |name: &str, v: Option<f64>, min: f64, shown: String| {
        rows.push(vec![
            name.to_string(),
            shown,
            metrics::show(v),
            verdict(v.map(|v| v >= min - 1e-12)),
        ]);
    };
    for (key, name, min) in [
        ("classification.accuracy", "accuracy", 0.96),
        ("classification.precision_macro", "macro precision", 0.97),
        ("classification.recall_macro", "macro recall", 0.96),
        ("classification.f1_macro", "macro F1", 0.96),
        ("classification.auc_macro", "macro AUC", 0.99),
        (
            "classification_near_optimal.accuracy",
            "near-optimal accuracy",
            0.98,
        ),
        (
            "classification_near_optimal.f1_macro",
            "near-optimal macro F1",
            0.98,
        ),
    ] {
        at_least(name, get("policies", p, key), min, format!(">= {min:.2}"));
    }
    let supervised = m.first_of_kind("supervised");
    let open = get("open_loop", p, "classification.accuracy");
    match supervised.and_then(|s| Some((s, get("open_loop", s, "classification.accuracy")?))) {
        Some((s, theirs)) => at_least(
            "open-loop accuracy (render test split)",
            open,
            theirs - 0.02,
            format!(
                ">= {s}'s {} - 0.02 = {}",
                metrics::show(Some(theirs)),
                metrics::show(Some(theirs - 0.02))
            ),
        ),
        None => rows.push(vec![
            "open-loop accuracy (render test split)".into(),
            ">= the supervised policy's - 0.02".into(),
            metrics::show(open),
            "n/a (no supervised policy evaluated)".into(),
        ]),
    }
    let oracle = m.first_of_kind("oracle");
    let key = "centring_error_mm_budget_mean";
    let paired = oracle.and_then(|o| {
        let d = raw.get("paired_differences")?.get(p)?.get(o)?.get(key)?;
        Some((o, d.get("ratio")?.as_f64()?, d.get("ratio_ci95")))
    });
    match paired {
        Some((o, ratio, ci)) => {
            let ci = ci
                .and_then(Json::as_array)
                .and_then(|c| Some((c.first()?.as_f64()?, c.get(1)?.as_f64()?)))
                .map_or_else(String::new, |(lo, hi)| format!(" [{lo:.3}, {hi:.3}]"));
            rows.push(vec![
                format!("centring error (whole budget) / {o}'s, paired"),
                "<= 1.05".into(),
                format!("{ratio:.3}{ci}"),
                verdict(Some(ratio <= 1.05)),
            ]);
        }
        None => rows.push(vec![
            "centring error (whole budget) / the oracle's, paired".into(),
            "<= 1.05".into(),
            "n/a".into(),
            "n/a (no oracle policy evaluated)".into(),
        ]),
    }
    let lost = get("policies", p, "control.episodes_lost");
    rows.push(vec![
        "episodes lost".into(),
        "0".into(),
        metrics::show_as(lost, true),
        verdict(lost.map(|v| v == 0.0)),
    ]);
    let v = get("policies", p, "control.in_view_fraction");
    rows.push(vec![
        "marker in view, share of steps".into(),
        ">= 0.999".into(),
        metrics::show(v),
        verdict(v.map(|v| v >= 0.999)),
    ]);
    vec![
        Block::Heading(2, format!("Goal, {p}")),
        Block::Para("The bar the project set for its DQN: the paper's figures beaten on the held-out test scenes (closed loop unless said), near-optimal moves, reading the frame as well as the supervised policy, and control as good as the oracle's.".into()),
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

/// A metric of a block as the tables print it, with its 95% interval from the block's `ci95`
/// when there is one; "-" where the block or the metric is absent.
fn cell(block: Option<&Json>, key: &str, scale: f64) -> String {
    let Some(b) = block.filter(|b| !b.is_null()) else {
        return "-".into();
    };
    let v = b.get(key);
    let integer = v.is_some_and(|v| v.is_u64() || v.is_i64());
    let x = v.and_then(Json::as_f64).map(|x| x * scale);
    let mut out = metrics::show_as(x, integer);
    if let Some([lo, hi]) = b
        .get("ci95")
        .and_then(|c| c.get(key))
        .and_then(Json::as_array)
        .and_then(|a| Some([a.first()?.as_f64()?, a.get(1)?.as_f64()?]))
    {
        out.push_str(&format!(
            " [{}, {}]",
            metrics::show(Some(lo * scale)),
            metrics::show(Some(hi * scale))
        ));
    }
    out
}

/// The near-optimal epsilon of the run, um, for headers ("10 um"); None if the file lacks it.
fn epsilon_um(raw: &Json) -> Option<f64> {
    raw.get("near_optimal")?
        .get("epsilon_mm")?
        .as_f64()
        .map(|e| e * 1000.0)
}

/// What the closed- and open-loop classification figures are measured on, for the reader.
pub(crate) const SCOPE_NOTE: &str = "Closed loop, each policy is scored on the states it visited itself: a policy that keeps the marker near the centre is scored mostly on frames near the centre, where the label is hardest, and another policy on other frames, so closed-loop classification figures do not compare like with like. The open-loop block labels the same frames for every policy (the render stage's test split, recorded under the behaviour policy): that is the like-for-like comparison of how well each policy reads the frame.";

/// The compact main tables: per policy, the headline classification (strict and near-optimal)
/// and control figures with their intervals, closed loop, then open loop.
pub(crate) fn main_tables(m: &Metrics, raw: &Json) -> Vec<Block> {
    let eps = epsilon_um(raw)
        .map(|e| format!("{e:.0} um"))
        .unwrap_or_else(|| "epsilon".into());
    let block = |root: &str, p: &str, section: &str| -> Option<Json> {
        raw.get(root)?.get(p)?.get(section).cloned()
    };
    let mut out = vec![Block::Heading(2, "Main results".into())];
    let header: Vec<String> = [
        "policy",
        "accuracy",
        &format!("accuracy within {eps}"),
        "macro F1",
        "macro AUC",
        "mean regret, um",
        "centring error, mm (whole budget)",
        "within tolerance",
        "episodes lost",
    ]
    .map(String::from)
    .to_vec();
    let rows: Vec<Vec<String>> = m
        .policies
        .iter()
        .map(|(p, x)| {
            let c = block("policies", p, "classification");
            let n = block("policies", p, "classification_near_optimal");
            let k = block("policies", p, "control");
            vec![
                format!("{p} ({})", x.kind),
                cell(c.as_ref(), "accuracy", 1.0),
                cell(n.as_ref(), "accuracy", 1.0),
                cell(c.as_ref(), "f1_macro", 1.0),
                cell(c.as_ref(), "auc_macro", 1.0),
                cell(c.as_ref(), "regret_mm_mean", 1000.0),
                cell(k.as_ref(), "centring_error_mm_budget_mean", 1.0),
                cell(k.as_ref(), "within_tolerance_fraction", 1.0),
                cell(k.as_ref(), "episodes_lost", 1.0),
            ]
        })
        .collect();
    out.push(Block::Para(format!("Closed loop on the held-out test scenes. Brackets: 95% bootstrap intervals over test episodes. Accuracy within {eps}: the chosen move's predicted distance within {eps} of the best move's. The centring error runs over the whole step budget: a step never played after the marker was lost counts at the error with which it was lost.")));
    out.push(Block::Table { header, rows });
    if !m.open_loop.is_empty() {
        let header: Vec<String> = [
            "policy",
            "accuracy",
            &format!("accuracy within {eps}"),
            "macro F1",
            "macro AUC",
            "mean regret, um",
        ]
        .map(String::from)
        .to_vec();
        let rows = m
            .open_loop
            .keys()
            .map(|p| {
                let c = block("open_loop", p, "classification");
                let n = block("open_loop", p, "classification_near_optimal");
                vec![
                    p.clone(),
                    cell(c.as_ref(), "accuracy", 1.0),
                    cell(n.as_ref(), "accuracy", 1.0),
                    cell(c.as_ref(), "f1_macro", 1.0),
                    cell(c.as_ref(), "auc_macro", 1.0),
                    cell(c.as_ref(), "regret_mm_mean", 1000.0),
                ]
            })
            .collect();
        out.push(Block::Para("Open loop on the render stage's test frames (the same frames for every policy); intervals resample its episodes.".into()));
        out.push(Block::Table { header, rows });
    }
    out.push(Block::Para(SCOPE_NOTE.into()));
    out.extend(paired_table(raw));
    out.extend(mcnemar_table(raw));
    out
}

/// Each learned policy against each baseline on the open-loop frames: McNemar's exact test.
fn mcnemar_table(raw: &Json) -> Vec<Block> {
    let Some(all) = raw.get("open_loop_mcnemar").and_then(Json::as_object) else {
        return Vec::new();
    };
    let count = |t: &Json, k: &str| t.get(k).map_or("-".into(), |v| v.to_string());
    let mut rows = Vec::new();
    for (learned, versus) in all {
        for (baseline, t) in versus.as_object().into_iter().flatten() {
            let p = t.get("p_value").and_then(Json::as_f64);
            rows.push(vec![
                format!("{learned} vs {baseline}"),
                count(t, "frames"),
                count(t, "only_learned_right"),
                count(t, "only_baseline_right"),
                p.map_or("-".into(), metrics::p_value),
            ]);
        }
    }
    if rows.is_empty() {
        return Vec::new();
    }
    vec![
        Block::Para("McNemar's exact test on the open-loop frames both policies labelled: the frames only one of the two got right (the action is the oracle's label), and the two-sided p-value of that split under no difference.".into()),
        Block::Table {
            header: [
                "comparison",
                "frames",
                "only learned right",
                "only baseline right",
                "p",
            ]
            .map(String::from)
            .to_vec(),
            rows,
        },
    ]
}

/// Each learned policy minus each baseline, paired over the same resampled test scenes.
fn paired_table(raw: &Json) -> Vec<Block> {
    let Some(paired) = raw.get("paired_differences").and_then(Json::as_object) else {
        return Vec::new();
    };
    let mut rows = Vec::new();
    for (learned, versus) in paired {
        let Some(versus) = versus.as_object() else {
            continue;
        };
        for (baseline, metrics_of) in versus {
            let pick = |key: &str, what: &str, ci: &str| -> String {
                let Some(x) = metrics_of.get(key) else {
                    return "-".into();
                };
                let mut out = metrics::show(x.get(what).and_then(Json::as_f64));
                if let Some([lo, hi]) = x
                    .get(ci)
                    .and_then(Json::as_array)
                    .and_then(|a| Some([a.first()?.as_f64()?, a.get(1)?.as_f64()?]))
                {
                    out.push_str(&format!(
                        " [{}, {}]",
                        metrics::show(Some(lo)),
                        metrics::show(Some(hi))
                    ));
                }
                out
            };
            rows.push(vec![
                format!("{learned} vs {baseline}"),
                pick("centring_error_mm_budget_mean", "difference", "ci95"),
                pick("centring_error_mm_budget_mean", "ratio", "ratio_ci95"),
                pick("within_tolerance_fraction", "difference", "ci95"),
                pick("in_view_fraction", "difference", "ci95"),
            ]);
        }
    }
    if rows.is_empty() {
        return Vec::new();
    }
    vec![
        Block::Para("Paired comparisons: each learned policy minus each baseline, both measured on the same resampled sets of test scenes (95% paired bootstrap intervals in brackets). An interval that excludes 0 (or 1, for the ratio) is a difference the test scenes resolve.".into()),
        Block::Table {
            header: [
                "comparison",
                "centring error difference, mm",
                "centring error ratio",
                "within tolerance difference",
                "in view difference",
            ]
            .map(String::from)
            .to_vec(),
            rows,
        },
    ]
}

/// The near-optimal accuracy of every policy as epsilon grows from 0 to half a pixel: closed
/// loop, and open loop where the file has it (one figure each, so colours stay distinct).
pub(crate) fn epsilon_figures(m: &Metrics, raw: &Json) -> Result<Vec<Block>, ReportError> {
    const TITLE: &str = "Accuracy against epsilon";
    let curves = |root: &str| -> Vec<Series> {
        let Some(obj) = raw.get(root).and_then(Json::as_object) else {
            return Vec::new();
        };
        obj.iter()
            .filter_map(|(p, x)| {
                let c = x.get("near_optimal_accuracy_by_epsilon")?;
                let e = c.get("epsilon_mm")?.as_array()?;
                let a = c.get("accuracy")?.as_array()?;
                let points: Vec<(f64, f64)> = e
                    .iter()
                    .zip(a)
                    .filter_map(|(e, a)| Some((e.as_f64()? * 1000.0, a.as_f64()?)))
                    .collect();
                let kind = m.policies.get(p).map(|x| x.kind.as_str()).unwrap_or("");
                (!points.is_empty()).then(|| Series {
                    name: format!("{p} ({kind})"),
                    points,
                })
            })
            .collect()
    };
    let half_px_um = raw
        .get("near_optimal")
        .and_then(|n| n.get("half_pixel_mm"))
        .and_then(Json::as_f64)
        .map(|x| x * 1000.0);
    let eps = epsilon_um(raw)
        .map(|e| format!(" The run's epsilon is {e:.0} um."))
        .unwrap_or_default();
    let mut out = Vec::new();
    for (root, file, mode, on) in [
        (
            "policies",
            "fig_accuracy_vs_epsilon.png",
            "closed loop",
            "each policy's own closed-loop test steps",
        ),
        (
            "open_loop",
            "fig_accuracy_vs_epsilon_open_loop.png",
            "open loop",
            "the render stage's test frames, the same for every policy",
        ),
    ] {
        let series = curves(root);
        if series.is_empty() {
            if root == "policies" {
                out.push(missing(
                    TITLE,
                    "metrics.json has no near_optimal_accuracy_by_epsilon (an evaluate stage of an older fovea)",
                ));
            }
            continue;
        }
        let axes = Axes {
            title: format!("Share of moves within epsilon of the best move, {mode}"),
            x: "epsilon, um (retina plane)".into(),
            y: "accuracy".into(),
            y_range: Some((0.0, 1.02 + 0.07 * series.len() as f64)),
            y_names: Vec::new(),
        };
        out.push(figure(
            file,
            &format!("{TITLE}, {mode}"),
            format!(
                "For each policy, the share of its moves whose predicted distance (the oracle's one-step prediction) is within epsilon of the best move's, from epsilon 0 (the strict label, up to exact ties) to half a pixel at the retina plane ({} um), on {on}.{eps}",
                metrics::show(half_px_um)
            ),
            plot::line_chart(&axes, &series, false),
        )?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn classification(acc: f64, f1: f64) -> Json {
        json!({"accuracy": acc, "precision_macro": 0.98, "recall_macro": 0.97,
               "f1_macro": f1, "auc_macro": 0.995})
    }

    /// Each goal row compares the measured figure with its threshold: the open-loop one
    /// against the supervised policy's, the centring one through the paired ratio.
    #[test]
    fn the_goal_table_checks_each_criterion_against_its_threshold() {
        let raw = json!({
            "actions": ["a", "b"],
            "policies": {
                "dqn": {"kind": "dqn",
                        "classification": classification(0.961, 0.97),
                        "classification_near_optimal": classification(0.979, 0.985),
                        "control": {"episodes_lost": 0, "in_view_fraction": 1.0}},
                "sup": {"kind": "supervised", "classification": classification(0.97, 0.97)},
                "orc": {"kind": "oracle", "classification": classification(1.0, 1.0)},
            },
            "open_loop": {
                "dqn": {"classification": classification(0.94, 0.9)},
                "sup": {"classification": classification(0.965, 0.9)},
            },
            "paired_differences": {"dqn": {"orc": {"centring_error_mm_budget_mean":
                {"difference": 0.01, "ratio": 1.06, "ratio_ci95": [1.01, 1.1]}}}},
        });
        let m = Metrics::parse(&raw).unwrap();
        let blocks = bar_table(&m, &raw, Some("dqn"));
        let Some(Block::Table { rows, .. }) =
            blocks.iter().find(|b| matches!(b, Block::Table { .. }))
        else {
            panic!("no table: {blocks:?}")
        };
        let met = |name: &str| {
            rows.iter()
                .find(|r| r[0].starts_with(name))
                .unwrap_or_else(|| panic!("no row {name}: {rows:?}"))[3]
                .clone()
        };
        assert_eq!(met("accuracy"), "yes");
        assert_eq!(met("near-optimal accuracy"), "no");
        assert_eq!(met("near-optimal macro F1"), "yes");
        // 0.94 < 0.965 - 0.02.
        assert_eq!(met("open-loop accuracy"), "no");
        assert_eq!(met("centring error"), "no");
        assert_eq!(met("episodes lost"), "yes");
        assert_eq!(met("marker in view"), "yes");
    }
}
