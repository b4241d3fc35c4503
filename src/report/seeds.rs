//! The page of a `training_seed` sweep: `seeds.md` and its performance-profile figures, drawn
//! from `seeds.json` alone (written by `evaluation::seeds`), as a report is drawn from
//! `metrics.json`. Every number on the page is one `seeds.json` holds.

use super::doc::{Block, Document};
use super::figures::figure;
use super::plot::{self, Axes, Series};
use super::ReportError;
use crate::dataset::atomic::write_file;
use serde_json::Value as Json;
use std::path::Path;

/// The metrics in page order: `(seeds.json key, title, scale to the shown unit, unit)`.
const METRICS: [(&str, &str, f64, &str); 3] = [
    ("strict_accuracy", "Open-loop strict accuracy", 100.0, "%"),
    (
        "centring_error_mm",
        "Closed-loop centring error",
        1000.0,
        "um",
    ),
    (
        "within_tolerance_fraction",
        "Closed-loop time within tolerance",
        100.0,
        "%",
    ),
];

/// Writes `seeds.md` and `figures/seeds_profile_<metric>.png` into `dir` from `dir/seeds.json`.
pub fn write(dir: &Path) -> Result<(), ReportError> {
    let raw = super::publish::read_json(&dir.join("seeds.json"))?;
    let doc = document(&raw)?;
    std::fs::create_dir_all(dir.join("figures")).map_err(|e| ReportError::io(dir, e))?;
    for f in doc.figures() {
        write_file(&dir.join(&f.file), &f.png)?;
    }
    write_file(
        &dir.join("seeds.md"),
        super::markdown::render(&doc).as_bytes(),
    )?;
    Ok(())
}

/// The page's document.
pub(crate) fn document(raw: &Json) -> Result<Document, ReportError> {
    let runs = raw["runs"].as_array().cloned().unwrap_or_default();
    let seeds: Vec<String> = runs
        .iter()
        .map(|r| r["training_seed"].to_string())
        .collect();
    let boot = &raw["bootstrap"];
    let mut blocks = vec![Block::Para(format!(
        "{} trainings of every learned policy, with training seeds {}, on the same datasets; \
         each evaluated on the same test scenes and held-out episodes. Intervals are 95% \
         stratified-bootstrap intervals over seeds and scenes ({} replicates; profiles {}).",
        runs.len(),
        seeds.join(", "),
        boot["interval_reps"],
        boot["profile_reps"],
    ))];
    for (key, title, scale, unit) in METRICS {
        let m = &raw["metrics"][key];
        if m.is_null() {
            continue;
        }
        blocks.push(Block::Heading(2, format!("{title} ({unit})")));
        blocks.push(Block::Para(format!(
            "A run is {}; {} of them per seed. Unit: {}.",
            text(&m["run"]),
            m["scenes"],
            text(&m["unit"])
        )));
        blocks.push(aggregate_table(m, scale));
        blocks.push(improvement_table(m));
        blocks.push(profile_figure(key, title, m, scale, unit)?);
    }
    blocks.push(Block::Heading(2, "Each seed".into()));
    blocks.push(per_seed_table(raw, &runs));
    if let Some(t) = mcnemar_table(raw) {
        blocks.push(Block::Heading(
            2,
            "McNemar's test on the open-loop frames, per seed".into(),
        ));
        blocks.push(t);
    }
    blocks.push(Block::Heading(2, "Definitions".into()));
    blocks.push(Block::List(
        raw["definitions"]
            .as_object()
            .into_iter()
            .flatten()
            .map(|(k, v)| format!("{k}: {}", text(v)))
            .collect(),
    ));
    Ok(Document {
        title: format!("Training seeds: {} variants", runs.len()),
        blocks,
    })
}

fn text(v: &Json) -> String {
    v.as_str().map_or_else(|| v.to_string(), str::to_string)
}

fn num(v: &Json, scale: f64) -> String {
    v.as_f64()
        .map_or_else(|| "n/a".into(), |x| format!("{:.1}", x * scale))
}

fn with_ci(point: &Json, ci: &Json, scale: f64) -> String {
    format!(
        "{} [{}, {}]",
        num(point, scale),
        num(&ci[0], scale),
        num(&ci[1], scale)
    )
}

/// Policy | kind | trained | mean | IQM over runs | IQM over seed means, each with its interval.
fn aggregate_table(m: &Json, scale: f64) -> Block {
    let header = [
        "policy",
        "kind",
        "trained",
        "mean [95% CI]",
        "IQM [95% CI]",
        "IQM of seed means [95% CI]",
    ];
    let rows = m["policies"]
        .as_object()
        .into_iter()
        .flatten()
        .map(|(name, p)| {
            let (r, s) = (&p["runs"], &p["seed_means"]);
            vec![
                name.clone(),
                text(&p["kind"]),
                if p["trained"].as_bool() == Some(true) {
                    "yes".into()
                } else {
                    "no: the same scores in every variant".into()
                },
                with_ci(&r["mean"], &r["mean_ci"], scale),
                with_ci(&r["iqm"], &r["iqm_ci"], scale),
                with_ci(&s["iqm"], &s["iqm_ci"], scale),
            ]
        })
        .collect();
    Block::Table {
        header: header.iter().map(|h| h.to_string()).collect(),
        rows,
    }
}

/// X | Y | P(X improves on Y) [95% CI], for every learned X.
fn improvement_table(m: &Json) -> Block {
    let p3 = |v: &Json| {
        v.as_f64()
            .map_or_else(|| "n/a".into(), |x| format!("{x:.3}"))
    };
    let mut rows = Vec::new();
    for (x, versus) in m["probability_of_improvement"]
        .as_object()
        .into_iter()
        .flatten()
    {
        for (y, imp) in versus.as_object().into_iter().flatten() {
            rows.push(vec![
                x.clone(),
                y.clone(),
                format!(
                    "{} [{}, {}]",
                    p3(&imp["p"]),
                    p3(&imp["ci"][0]),
                    p3(&imp["ci"][1])
                ),
            ]);
        }
    }
    Block::Table {
        header: vec!["X".into(), "Y".into(), "P(X improves on Y) [95% CI]".into()],
        rows,
    }
}

/// Each policy's performance profile (the fraction of runs better than each threshold).
fn profile_figure(
    key: &str,
    title: &str,
    m: &Json,
    scale: f64,
    unit: &str,
) -> Result<Block, ReportError> {
    let series: Vec<Series> = m["policies"]
        .as_object()
        .into_iter()
        .flatten()
        .map(|(name, p)| {
            let pr = &p["profile"];
            let xs = pr["thresholds"].as_array().cloned().unwrap_or_default();
            let ys = pr["fractions"].as_array().cloned().unwrap_or_default();
            let points = xs
                .iter()
                .zip(&ys)
                .filter_map(|(x, y)| Some((x.as_f64()? * scale, y.as_f64()?)))
                .collect();
            Series {
                name: name.clone(),
                points,
            }
        })
        .collect();
    let better = if m["orientation"] == "lower_is_better" {
        "below"
    } else {
        "above"
    };
    let axes = Axes {
        title: format!("Performance profile: {title}"),
        x: format!("threshold ({unit})"),
        y: format!("fraction of runs {better} the threshold"),
        y_range: Some((0.0, 1.0)),
        y_names: Vec::new(),
    };
    figure(
        &format!("seeds_profile_{key}.png"),
        &format!("Performance profile: {title}"),
        format!(
            "For each threshold, the fraction of (seed, scene) runs of each policy scoring \
             {better} it (seeds.json, metrics.{key}.policies.*.profile; the 95% bands are there)."
        ),
        plot::line_chart(&axes, &series, true),
    )
}

/// Seed | each policy's mean of each metric on that seed.
fn per_seed_table(raw: &Json, runs: &[Json]) -> Block {
    let mut header = vec!["training seed".to_string()];
    let mut columns: Vec<(Json, f64)> = Vec::new();
    for (key, _, scale, unit) in METRICS {
        for (name, p) in raw["metrics"][key]["policies"]
            .as_object()
            .into_iter()
            .flatten()
        {
            header.push(format!("{name} {key} ({unit})"));
            columns.push((p["runs"]["seed_means"].clone(), scale));
        }
    }
    let rows = runs
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let mut row = vec![r["training_seed"].to_string()];
            row.extend(columns.iter().map(|(c, scale)| num(&c[i], *scale)));
            row
        })
        .collect();
    Block::Table { header, rows }
}

/// Learned | baseline | seeds where each was significantly better | each seed's p-value.
fn mcnemar_table(raw: &Json) -> Option<Block> {
    let all = raw["open_loop_mcnemar"].as_object()?;
    let mut rows = Vec::new();
    for (learned, versus) in all {
        for (baseline, t) in versus.as_object().into_iter().flatten() {
            let ps: Vec<String> = t["p_values"]
                .as_array()
                .into_iter()
                .flatten()
                .map(|p| p.as_f64().map_or("n/a".into(), super::metrics::p_value))
                .collect();
            rows.push(vec![
                learned.clone(),
                baseline.clone(),
                t["learned_better_p05"].to_string(),
                t["baseline_better_p05"].to_string(),
                ps.join(", "),
            ]);
        }
    }
    (!rows.is_empty()).then(|| Block::Table {
        header: vec![
            "learned".into(),
            "baseline".into(),
            "seeds learned better (p < 0.05)".into(),
            "seeds baseline better (p < 0.05)".into(),
            "p per seed".into(),
        ],
        rows,
    })
}
