//! The report stage's content: `report.md`, a self-contained `report.html`, a copy of the
//! evaluate stage's `metrics.json` and the figures as PNG, built from one run's outputs.
//!
//! - [`sources`]: which stage folders a report reads (through the stage graph);
//! - [`metrics`], [`tables`]: its inputs (metrics.json; predictions.parquet and steps.csv as
//!   polars DataFrames), [`aggregate`]: the polars aggregations over them;
//! - [`figures`]: the paper's figures (Figs 8-19) from our run, by family, drawn with
//!   [`plot`]; [`provenance`]: how the run was made;
//! - [`doc`]: the document model, rendered by [`markdown`] and [`html`];
//! - [`diff`]: `fovea diff`, two reports' metrics side by side.
//!
//! Everything in a report except the timing block (wall time and peak memory) is a function of
//! the run's outputs, so two runs of the same pipeline give identical figures, metrics.json and,
//! timing aside, identical text.

pub(crate) mod aggregate;
pub mod diff;
pub mod doc;
pub(crate) mod figures;
pub(crate) mod html;
pub(crate) mod markdown;
pub(crate) mod metrics;
pub(crate) mod plot;
pub(crate) mod provenance;
pub mod publish;
pub mod seeds;
pub mod sources;
pub(crate) mod tables;

use crate::agent::log::TrainingLog;
use crate::pipeline::config::ReportConfig;
use crate::pipeline::Pipeline;
use doc::{Block, Document};
use figures::training::TrainLogs;
use metrics::Metrics;
use serde_json::Value as Json;
use sources::Sources;
use std::path::{Path, PathBuf};

/// File names inside the report folder.
pub(crate) const MARKDOWN: &str = "report.md";
pub(crate) const HTML: &str = "report.html";
pub(crate) const METRICS: &str = "metrics.json";
pub(crate) const PREDICTIONS: &str = "predictions.parquet";
pub(crate) const STEPS: &str = "steps.csv";

/// Why a report could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
    #[error(transparent)]
    Table(#[from] tables::TableError),
    #[error(transparent)]
    Log(#[from] crate::agent::log::LogError),
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    /// A stage folder's manifest, read to find a sharded split's files.
    #[error(transparent)]
    Output(#[from] crate::store::OutputError),
    #[error("figure {figure}: {source}")]
    Plot {
        figure: String,
        #[source]
        source: plot::PlotError,
    },
    #[error("aggregating the report's tables: {0}")]
    Polars(#[from] polars::prelude::PolarsError),
}

impl ReportError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> ReportError {
        ReportError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// A finished report, in memory: the files to write, by path relative to the report folder.
#[derive(Debug, Clone)]
pub(crate) struct Built {
    pub files: Vec<(String, Vec<u8>)>,
    pub figures: usize,
}

/// The headline numbers of the shown policy, each as `what: value`. The regret is shown in
/// micrometres: a good policy's is a fraction of a micrometre, which three decimals of a
/// millimetre would show as 0.000.
fn at_a_glance(raw: &Json, policy: &str) -> Vec<String> {
    let flat = metrics::flatten(raw);
    let ints = metrics::integer_keys(raw);
    let full = |k: &str| format!("policies.{policy}.{k}");
    let mut out = Vec::new();
    for (key, what, scale) in [
        (
            "classification.accuracy",
            "accuracy against the oracle label",
            1.0,
        ),
        (
            "classification_near_optimal.accuracy",
            "accuracy with near-optimal moves counted correct",
            1.0,
        ),
        ("classification.f1_macro", "macro F1", 1.0),
        ("classification.auc_macro", "macro AUC", 1.0),
        (
            "classification.regret_mm_mean",
            "mean one-step regret of the chosen moves, um",
            1000.0,
        ),
        (
            "control.in_view_fraction",
            "share of steps with the marker in view",
            1.0,
        ),
        (
            "control.centring_error_mm_budget_mean",
            "mean centring error over the whole step budget, mm",
            1.0,
        ),
        (
            "control.episodes_lost",
            "test episodes in which the marker was lost",
            1.0,
        ),
    ] {
        if let Some(v) = flat.get(&full(key)).copied().flatten() {
            let shown = metrics::show_as(Some(v * scale), ints.contains(&full(key)));
            out.push(format!("{what}: {shown}"));
        }
    }
    out
}

/// Builds the report for the stages in `sources` (see the module doc for what it holds).
pub(crate) fn build(
    pipeline: &Pipeline,
    sources: &Sources,
    cfg: &ReportConfig,
) -> Result<Built, ReportError> {
    let eval_dir = &sources.evaluate.dir;
    let metrics_path = eval_dir.join(METRICS);
    let metrics_bytes =
        std::fs::read(&metrics_path).map_err(|e| ReportError::io(&metrics_path, e))?;
    let bad = |message: String| ReportError::Input {
        path: metrics_path.clone(),
        message,
    };
    let raw: Json =
        serde_json::from_slice(&metrics_bytes).map_err(|e| bad(format!("not JSON: {e}")))?;
    let mut m = Metrics::parse(&raw)
        .map_err(|e| bad(format!("does not follow the evaluate contract: {e}")))?;
    let primary = match &cfg.policy {
        Some(p) => Some(m.primary(Some(p)).ok_or_else(|| {
            bad(format!(
                "the report's policy {p:?} is not among the evaluated policies ({})",
                m.policies.keys().cloned().collect::<Vec<_>>().join(", ")
            ))
        })?),
        None => m.primary(None),
    }
    .map(str::to_string);

    // The test split as the render stage's manifest lists it (`shard=K/` files when sharded).
    let test_files = match &sources.render {
        Some(r) => crate::store::split_files(&r.dir, "test.parquet")?,
        None => Vec::new(),
    };
    // The sample frames only: picked from the states (read without images), then read.
    let frames = if test_files.is_empty() {
        None
    } else {
        let (states, meta) = crate::dataset::read_states_of(&test_files)?;
        let picks: Vec<std::ops::Range<usize>> =
            figures::frames::spread(states.len(), cfg.sample_frames)
                .into_iter()
                .map(|i| i..i + 1)
                .collect();
        let (picked, _) = crate::dataset::read_frames_ranges_of(&test_files, &picks)?;
        Some((picked, meta))
    };
    if m.actions.is_empty() {
        if let Some((_, meta)) = &frames {
            m.actions = meta.action_names.clone();
        }
    }
    let pred_path = eval_dir.join(PREDICTIONS);
    let predictions = if pred_path.exists() {
        Some(tables::read_predictions(&pred_path, m.actions.len())?)
    } else {
        None
    };
    let mut logs = Vec::new();
    for t in &sources.trains {
        let steps_path = t.dir.join(STEPS);
        logs.push(TrainLogs {
            stage: t.name.clone(),
            log: TrainingLog::read(&t.dir)?,
            steps: if steps_path.exists() {
                Some(tables::read_steps(&steps_path)?)
            } else {
                None
            },
        });
    }

    let mut blocks = Vec::new();
    let c = &pipeline.config;
    blocks.push(Block::Para(format!(
        "What this run of pipeline {} measured: how well each policy keeps the instrument's marker centred in the microscope's field of view on held-out test scenes, against which baselines, and how the run was made. Every number and figure below comes from this run's outputs.",
        c.name
    )));
    if let Some(p) = &primary {
        let glance = at_a_glance(&raw, p);
        if !glance.is_empty() {
            blocks.push(Block::Heading(
                2,
                format!("At a glance: {p} ({})", m.policies[p].kind),
            ));
            blocks.push(Block::List(glance));
        }
    }
    // Results first: the paper's figures beside ours and the headline figures, then the compact
    // main tables; the full metric tables after the figures.
    blocks.extend(figures::evaluation::paper_table(&m, primary.as_deref()));
    blocks.push(figures::evaluation::bars(&m)?);
    blocks.extend(figures::evaluation::epsilon_figures(&m, &raw)?);
    blocks.extend(figures::evaluation::main_tables(&m, &raw));
    blocks.extend(figures::evaluation::bar_table(&m, &raw, primary.as_deref()));
    blocks.extend(figures::servo::servo_section(&raw));
    blocks.extend(figures::robustness::section(&raw, eval_dir)?);
    blocks.push(Block::Heading(2, "Test-set classification".into()));
    blocks.extend(figures::evaluation::figures(&m, primary.as_deref())?);
    blocks.extend(figures::evaluation::per_action_table(
        &m,
        &raw,
        primary.as_deref(),
    ));
    blocks.push(Block::Heading(2, "Behaviour on the test scenes".into()));
    match (&predictions, &primary) {
        (Some(df), Some(p)) => blocks.extend(figures::behaviour::figures(df, p, &m.actions)?),
        _ => blocks.push(figures::missing(
            "Figs 14, 16, 17, 18",
            format!("the evaluate stage wrote no {PREDICTIONS} (or evaluated no policy)"),
        )),
    }
    if cfg.sample_frames > 0 {
        blocks.push(Block::Heading(2, "Sample test frames".into()));
        match &frames {
            Some((f, _)) => blocks.extend(figures::frames::strip(
                f,
                predictions.as_ref(),
                primary.as_deref(),
                &m.actions,
            )?),
            None => blocks.push(figures::missing(
                "Sample test frames",
                "no render stage upstream wrote a test split",
            )),
        }
    }
    blocks.push(Block::Heading(2, "Training".into()));
    blocks.extend(figures::training::curves(&logs)?);
    blocks.extend(figures::training::early_late(&logs, &m.actions)?);
    blocks.extend(figures::evaluation::tables(&m, &raw));
    if !m.definitions.is_empty() {
        blocks.push(Block::Heading(2, "Metric definitions".into()));
        let mut defs = Vec::new();
        if let Some(l) = &m.label {
            defs.push(format!("label: {l}"));
        }
        defs.push(format!("averaging: {}", figures::evaluation::AVERAGING));
        let flat = metrics::flatten(&raw);
        let tolerance = flat
            .iter()
            .find(|(k, _)| k.ends_with(".control.tolerance_mm"))
            .and_then(|(_, v)| *v);
        if let Some(t) = tolerance {
            defs.push(format!("tolerance: the marker counts as centred within {t} mm of the field-of-view centre (retina plane)"));
        }
        if let Some(e) = raw
            .get("near_optimal")
            .and_then(|n| n.get("epsilon_mm"))
            .and_then(Json::as_f64)
        {
            defs.push(format!("epsilon: a move counts as near-optimal within {e} mm ({} um) of the best move's predicted distance, fixed before the run", e * 1000.0));
        }
        defs.extend(m.definitions.iter().map(|(k, d)| format!("{k}: {d}")));
        blocks.push(Block::List(defs));
    }
    blocks.extend(provenance::blocks(pipeline, sources, &raw)?);

    let doc = Document {
        title: format!("fovea report: {}", c.name),
        blocks,
    };
    let mut files: Vec<(String, Vec<u8>)> = vec![
        (MARKDOWN.to_string(), markdown::render(&doc).into_bytes()),
        (HTML.to_string(), html::render(&doc).into_bytes()),
        (METRICS.to_string(), metrics_bytes),
    ];
    let figs = doc.figures();
    let count = figs.len();
    files.extend(figs.into_iter().map(|f| (f.file.clone(), f.png.clone())));
    Ok(Built {
        files,
        figures: count,
    })
}

/// Writes a built report's files under `dir` (creating `figures/`).
pub(crate) fn write_files(built: &Built, dir: &Path) -> Result<(), ReportError> {
    for (name, bytes) in &built.files {
        let path = dir.join(name);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| ReportError::io(parent, e))?;
        }
        std::fs::write(&path, bytes).map_err(|e| ReportError::io(&path, e))?;
    }
    Ok(())
}

#[cfg(test)]
mod glance_tests {
    use super::*;

    #[test]
    fn the_glance_shows_the_regret_in_micrometres_and_counts_as_integers() {
        let raw = serde_json::json!({
            "policies": {"dqn": {
                "classification": {"accuracy": 0.973, "regret_mm_mean": 0.0003},
                "control": {"episodes_lost": 0},
            }}
        });
        assert_eq!(
            at_a_glance(&raw, "dqn"),
            vec![
                "accuracy against the oracle label: 0.973",
                "mean one-step regret of the chosen moves, um: 0.300",
                "test episodes in which the marker was lost: 0",
            ]
        );
    }
}
