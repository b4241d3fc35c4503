//! The robustness benchmark in the report: for each held-out condition, a table of every
//! policy's figures at each severity level beside nominal (the change with its paired 95%
//! interval), and its figure of degradation curves: each policy's mean centring error from
//! nominal (severity 0) through the levels. Read from
//! `metrics.json`'s `robustness` block (`evaluation::conditions`); absent, the section is too.

use super::super::doc::Block;
use super::super::plot::{self, Axes, Series};
use super::super::ReportError;
use super::figure;
use serde_json::Value as Json;
use std::collections::BTreeMap;
use std::path::Path;

/// The figures a table shows per policy and level: `(metrics key, column title, scale)`; the
/// scale turns mm into um and fractions into percentage points.
const COLUMNS: [(&str, &str, f64); 5] = [
    ("centring_error_mm_mean", "centring error (um)", 1000.0),
    ("centring_error_mm_p95", "p95 (um)", 1000.0),
    ("within_tolerance_fraction", "within tolerance (pp)", 100.0),
    ("episodes_lost", "episodes lost", 1.0),
    ("accuracy", "open-loop accuracy (pp)", 100.0),
];

/// The robustness section, or nothing when the run has no conditions.
pub(crate) fn section(raw: &Json, eval_dir: &Path) -> Result<Vec<Block>, ReportError> {
    let Some(conditions) = raw.get("robustness").and_then(Json::as_object) else {
        return Ok(Vec::new());
    };
    let mut out = vec![
        Block::Heading(2, "Robustness: held-out surgical conditions".into()),
        Block::Para(
            "Each condition is applied at evaluation only, at increasing severity (1 the mildest): \
             every policy, frozen as trained, plays the same closed-loop scenes and labels the \
             same held-out episodes re-simulated and re-rendered under it. Each cell is the \
             figure under the level, then its change from nominal with the paired bootstrap 95% \
             interval in brackets (the same resampled scenes for both)."
                .into(),
        ),
    ];
    for (condition, levels) in conditions {
        let Some(levels) = levels.as_array() else {
            continue;
        };
        out.push(Block::Heading(3, format!("Condition: {condition}")));
        out.push(Block::List(
            levels
                .iter()
                .map(|l| format!("severity {}: {}", l["severity"], settings(l)))
                .collect(),
        ));
        out.push(table(levels));
        out.push(degradation_figure(condition, levels)?);
        out.extend(sample_strip(condition, levels.len(), eval_dir)?);
    }
    Ok(out)
}

/// A level's settings as `field = value` pairs.
fn settings(level: &Json) -> String {
    level["settings"]
        .as_object()
        .map(|m| {
            m.iter()
                .map(|(k, v)| format!("{k} = {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        })
        .unwrap_or_default()
}

/// One condition's table: a row per severity level and policy.
fn table(levels: &[Json]) -> Block {
    let mut header = vec!["severity".to_string(), "policy".to_string()];
    header.extend(COLUMNS.iter().map(|(_, title, _)| title.to_string()));
    let mut rows = Vec::new();
    for level in levels {
        let Some(policies) = level["policies"].as_object() else {
            continue;
        };
        for (policy, figures) in policies {
            let mut row = vec![level["severity"].to_string(), policy.clone()];
            row.extend(
                COLUMNS
                    .iter()
                    .map(|(key, _, scale)| cell(&figures[key], *scale)),
            );
            rows.push(row);
        }
    }
    Block::Table { header, rows }
}

/// `shifted (change [lo, hi])`, scaled; `-` where the figure is undefined.
fn cell(f: &Json, scale: f64) -> String {
    let num = |v: &Json| v.as_f64().map(|x| x * scale);
    let Some(shifted) = num(&f["shifted"]) else {
        return "-".into();
    };
    let digits = if scale == 1.0 { 0 } else { 1 };
    let mut s = format!("{shifted:.digits$}");
    if let Some(change) = num(&f["change"]) {
        s.push_str(&format!(" ({change:+.digits$}"));
        if let Some(ci) = f["change_ci95"].as_array() {
            let (lo, hi) = (
                ci[0].as_f64().unwrap_or(f64::NAN),
                ci[1].as_f64().unwrap_or(f64::NAN),
            );
            s.push_str(&format!(
                " [{:+.digits$}, {:+.digits$}]",
                lo * scale,
                hi * scale
            ));
        }
        s.push(')');
    }
    s
}

/// Mean centring error over severity (0: nominal) under `condition`, a line per policy.
fn degradation_figure(condition: &str, levels: &[Json]) -> Result<Block, ReportError> {
    let mut series: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    for level in levels {
        let severity = level["severity"].as_f64().unwrap_or(f64::NAN);
        for (policy, f) in level["policies"].as_object().into_iter().flatten() {
            let figure = &f["centring_error_mm_mean"];
            let points = series.entry(policy.clone()).or_default();
            if points.is_empty() {
                if let Some(n) = figure["nominal"].as_f64() {
                    points.push((0.0, n * 1000.0));
                }
            }
            if let Some(s) = figure["shifted"].as_f64() {
                points.push((severity, s * 1000.0));
            }
        }
    }
    let series: Vec<Series> = series
        .into_iter()
        .map(|(name, points)| Series { name, points })
        .collect();
    let axes = Axes {
        title: format!("Degradation under {condition}"),
        x: "severity (0: nominal)".into(),
        y: "mean centring error (um)".into(),
        y_range: None,
        y_names: Vec::new(),
    };
    figure(
        &format!("robustness_{condition}.png"),
        &format!("Robustness: {condition}"),
        format!(
            "Each policy's mean centring error on the closed-loop test scenes (um) on nominal \
             conditions (severity 0) and at each severity of {condition} (metrics.json, \
             robustness)."
        ),
        plot::line_chart(&axes, &series, false),
    )
}

/// The evaluate stage's sample frame of `condition` at nominal and at each of its `levels`
/// severities (`condition-<name>-<severity>.png`, severity 0 nominal), as its manifest lists
/// them, side by side; nothing when the stage wrote none (no open loop, or an evaluation made
/// before the samples existed).
fn sample_strip(
    condition: &str,
    levels: usize,
    eval_dir: &Path,
) -> Result<Vec<Block>, ReportError> {
    let Ok(manifest) = crate::store::Manifest::read(eval_dir) else {
        return Ok(Vec::new());
    };
    let mut tiles = Vec::new();
    for severity in 0..=levels {
        let file = format!("condition-{condition}-{severity}.png");
        if !manifest.files.iter().any(|(f, _)| *f == file) {
            return Ok(Vec::new());
        }
        let path = eval_dir.join(&file);
        let png = std::fs::read(&path).map_err(|e| ReportError::io(&path, e))?;
        let caption = match severity {
            0 => "nominal".to_string(),
            s => format!("severity {s}"),
        };
        tiles.push((caption, png));
    }
    Ok(vec![figure(
        &format!("robustness_{condition}_frames.png"),
        &format!("Sample frames: {condition}"),
        format!(
            "The middle frame of the first held-out episode, re-simulated and re-rendered under \
             each severity of {condition}, beside the same frame on nominal conditions \
             (the evaluate stage's condition-{condition}-*.png), enlarged."
        ),
        super::frames::captioned_row(&tiles),
    )?])
}
