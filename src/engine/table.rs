//! The comparison table at the end of a sweep: one row per variant, its matrix values, and the
//! final figures each of its stages measured.
//!
//! A stage's figures are read from the summary files it wrote, whatever its kind:
//! `metrics.json` (its top-level numbers, and an evaluate stage's headline figures of each
//! policy, [`HEADLINE`]) and a train stage's `eval.csv` (for each combination of the text
//! columns, such as `split`, the last row's numbers, `episode` and `step` left out). Nothing is
//! computed here: every number is one a stage wrote.

use crate::dataset::csv::{CsvTable, CsvWriter};
use crate::pipeline::overrides::{flow, Variant};
use std::collections::BTreeMap;
use std::path::Path;

/// Files of a stage folder that hold its figures.
const SUMMARY_FILES: [&str; 2] = ["metrics.json", "eval.csv"];

/// Columns that count rows rather than measure anything.
const INDEX_COLUMNS: [&str; 2] = ["episode", "step"];

/// An evaluate stage's figures per policy that a sweep is usually run to compare: column
/// `<stage>.<policy>.<name>` is `policies.<policy>.<path>` of its `metrics.json` (or, for the
/// open-loop one, `open_loop.<policy>.<path>`).
const HEADLINE: [(&str, &str, &[&str]); 6] = [
    ("accuracy", "policies", &["classification", "accuracy"]),
    ("f1_macro", "policies", &["classification", "f1_macro"]),
    (
        "near_optimal_accuracy",
        "policies",
        &["classification_near_optimal", "accuracy"],
    ),
    (
        "centring_error_mm",
        "policies",
        &["control", "centring_error_mm_budget_mean"],
    ),
    ("episodes_lost", "policies", &["control", "episodes_lost"]),
    (
        "open_loop_accuracy",
        "open_loop",
        &["classification", "accuracy"],
    ),
];

/// [`HEADLINE`]'s figures of every policy in an evaluate stage's `metrics.json` object `m`.
fn headline_figures(
    stage: &str,
    m: &serde_json::Map<String, serde_json::Value>,
    out: &mut BTreeMap<String, String>,
) {
    for (name, block, path) in HEADLINE {
        let Some(serde_json::Value::Object(policies)) = m.get(block) else {
            continue;
        };
        for (policy, v) in policies {
            let leaf = path.iter().try_fold(v, |v, k| v.get(k));
            if let Some(x) = leaf.filter(|x| x.is_number()) {
                out.insert(format!("{stage}.{policy}.{name}"), x.to_string());
            }
        }
    }
}

/// The table: header and rows of cells.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

/// Figures of one stage folder, as `<stage>.<group>.<column>` -> value text.
pub(crate) fn stage_figures(stage: &str, dir: &Path) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    for file in SUMMARY_FILES {
        let Ok(text) = std::fs::read_to_string(dir.join(file)) else {
            continue;
        };
        if file.ends_with(".json") {
            if let Ok(serde_json::Value::Object(m)) = serde_json::from_str(&text) {
                headline_figures(stage, &m, &mut out);
                for (k, v) in m {
                    if v.is_number() {
                        out.insert(format!("{stage}.{k}"), v.to_string());
                    }
                }
            }
        } else {
            csv_figures(stage, &text, &mut out);
        }
    }
    out
}

fn csv_figures(stage: &str, text: &str, out: &mut BTreeMap<String, String>) {
    // The path only labels errors, and a summary that does not parse has no figures.
    let Ok(table) = CsvTable::parse_lenient(text, Path::new(stage)) else {
        return;
    };
    let cols: Vec<&str> = table.header().iter().map(String::as_str).collect();
    let rows: Vec<Vec<&str>> = table
        .rows()
        .map(|r| (0..cols.len()).map(|c| r.text(c)).collect())
        .collect();
    let numeric: Vec<bool> = (0..cols.len())
        .map(|c| {
            rows.iter()
                .all(|r| r[c].is_empty() || r[c].parse::<f64>().is_ok())
        })
        .collect();
    // Last row of each group of text values.
    let mut last: BTreeMap<Vec<&str>, &Vec<&str>> = BTreeMap::new();
    for r in &rows {
        let group: Vec<&str> = (0..cols.len())
            .filter(|&c| !numeric[c])
            .map(|c| r[c])
            .collect();
        last.insert(group, r);
    }
    for (group, r) in last {
        for c in 0..cols.len() {
            if !numeric[c] || INDEX_COLUMNS.contains(&cols[c]) || r[c].is_empty() {
                continue;
            }
            let mut name = stage.to_string();
            for g in &group {
                name.push('.');
                name.push_str(g);
            }
            name.push('.');
            name.push_str(cols[c]);
            out.insert(name, r[c].to_string());
        }
    }
}

/// The table of `variants`, reading their stage folders under `root`.
pub fn compare(variants: &[Variant], root: &Path) -> Table {
    let axes: Vec<String> = variants
        .first()
        .map(|v| v.settings.iter().map(|s| s.path.clone()).collect())
        .unwrap_or_default();
    let mut figures: Vec<BTreeMap<String, String>> = Vec::new();
    let mut columns: Vec<String> = Vec::new();
    for v in variants {
        let mut f = BTreeMap::new();
        for stage in &v.pipeline.order {
            for dir in crate::store::Outputs::new(root, &v.name).candidates(stage) {
                f.extend(stage_figures(stage, &dir));
            }
        }
        for k in f.keys() {
            if !columns.contains(k) {
                columns.push(k.clone());
            }
        }
        figures.push(f);
    }
    let mut header = vec!["variant".to_string()];
    header.extend(axes.iter().cloned());
    header.extend(columns.iter().cloned());
    let rows = variants
        .iter()
        .zip(&figures)
        .map(|(v, f)| {
            let mut row = vec![v.name.clone()];
            row.extend(v.settings.iter().map(|s| flow(&s.value)));
            row.extend(
                columns
                    .iter()
                    .map(|c| f.get(c).cloned().unwrap_or_default()),
            );
            row
        })
        .collect();
    Table { header, rows }
}

impl Table {
    /// CSV text (cells holding a comma, a quote or a line end are quoted).
    pub fn to_csv(&self) -> String {
        let mut w = CsvWriter::with_header(&self.header);
        for r in &self.rows {
            w.row(r);
        }
        w.finish()
    }

    /// Aligned columns for a terminal.
    pub fn to_text(&self) -> String {
        let n = self.header.len();
        let width: Vec<usize> = (0..n)
            .map(|c| {
                std::iter::once(&self.header)
                    .chain(&self.rows)
                    .map(|r| r.get(c).map(|s| s.chars().count()).unwrap_or(0))
                    .max()
                    .unwrap_or(0)
            })
            .collect();
        let mut s = String::new();
        for r in std::iter::once(&self.header).chain(&self.rows) {
            let line: Vec<String> = (0..n)
                .map(|c| {
                    format!(
                        "{:<w$}",
                        r.get(c).cloned().unwrap_or_default(),
                        w = width[c]
                    )
                })
                .collect();
            s.push_str(line.join("  ").trim_end());
            s.push('\n');
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_evaluate_stage_gives_each_policys_headline_figures() {
        let m = serde_json::json!({
            "seed": 7,
            "policies": {
                "dqn": {
                    "classification": {"accuracy": 0.95, "f1_macro": 0.94},
                    "classification_near_optimal": {"accuracy": 0.98},
                    "control": {"centring_error_mm_budget_mean": 0.27, "episodes_lost": 0},
                },
                "servo": {"classification": {"accuracy": 0.7}},
            },
            "open_loop": {"dqn": {"classification": {"accuracy": 0.93}}},
        });
        let dir = std::env::temp_dir().join(format!("fovea-table-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("metrics.json"), m.to_string()).unwrap();
        let out = stage_figures("evaluate", &dir);
        std::fs::remove_dir_all(&dir).unwrap();
        let want: BTreeMap<String, String> = [
            ("evaluate.dqn.accuracy", "0.95"),
            ("evaluate.dqn.centring_error_mm", "0.27"),
            ("evaluate.dqn.episodes_lost", "0"),
            ("evaluate.dqn.f1_macro", "0.94"),
            ("evaluate.dqn.near_optimal_accuracy", "0.98"),
            ("evaluate.dqn.open_loop_accuracy", "0.93"),
            ("evaluate.seed", "7"),
            ("evaluate.servo.accuracy", "0.7"),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        assert_eq!(out, want);
    }

    #[test]
    fn takes_the_last_row_per_text_group() {
        let mut out = BTreeMap::new();
        csv_figures(
            "train",
            "episode,split,accuracy_vs_oracle,loss\n2,train,0.5,0.1\n2,val,0.4,\n4,train,0.75,0.05\n4,val,0.6,0.07\n",
            &mut out,
        );
        assert_eq!(out["train.train.accuracy_vs_oracle"], "0.75");
        assert_eq!(out["train.val.accuracy_vs_oracle"], "0.6");
        assert_eq!(out["train.val.loss"], "0.07");
        assert!(!out.keys().any(|k| k.ends_with("episode")));
    }
}
