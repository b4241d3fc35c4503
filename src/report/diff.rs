//! `fovea diff REPORT_A REPORT_B`: every metric of two reports' `metrics.json` side by side
//! with its change (B minus A), as an aligned text table, Markdown or JSON. A report is named
//! by its folder (`reports/<pipeline>/`, or an evaluate stage's folder) or its metrics file.

use super::metrics::{flatten, integer_keys, show_as};
use super::{ReportError, METRICS};
use serde_json::{json, Value as Json};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Output formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Table,
    Markdown,
    Json,
}

/// One metric of the two reports. Outer None: the report lacks the metric; inner None: the
/// report has it as null (undefined, e.g. an AUC with one class).
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub metric: String,
    pub a: Option<Option<f64>>,
    pub b: Option<Option<f64>>,
    /// Both reports write it as a whole number (a count).
    pub integer: bool,
}

/// One report's metrics: values by dotted key, and the keys written as whole numbers.
pub(crate) type Flat = (BTreeMap<String, Option<f64>>, BTreeSet<String>);

impl Row {
    /// B minus A, where both are numbers.
    pub(crate) fn change(&self) -> Option<f64> {
        Some(self.b.flatten()? - self.a.flatten()?)
    }
}

/// The metrics file a report argument names.
pub(crate) fn metrics_path(arg: &Path) -> PathBuf {
    if arg.is_dir() {
        arg.join(METRICS)
    } else {
        arg.to_path_buf()
    }
}

/// Every metric of the report at `arg`, flattened (see [`flatten`]).
pub fn load(arg: &Path) -> Result<Flat, ReportError> {
    let path = metrics_path(arg);
    let text = std::fs::read_to_string(&path).map_err(|e| ReportError::io(&path, e))?;
    let raw: Json = serde_json::from_str(&text).map_err(|e| ReportError::Input {
        path: path.clone(),
        message: format!("not JSON: {e}"),
    })?;
    if raw.get("policies").is_none() {
        return Err(ReportError::Input {
            path,
            message: "has no \"policies\": not a fovea metrics.json".into(),
        });
    }
    Ok((flatten(&raw), integer_keys(&raw)))
}

/// The union of both reports' metrics, in key order.
pub fn rows(a: &Flat, b: &Flat) -> Vec<Row> {
    let keys: BTreeSet<&String> = a.0.keys().chain(b.0.keys()).collect();
    keys.into_iter()
        .map(|k| Row {
            metric: k.clone(),
            a: a.0.get(k).copied(),
            b: b.0.get(k).copied(),
            integer: (a.1.contains(k) || !a.0.contains_key(k))
                && (b.1.contains(k) || !b.0.contains_key(k)),
        })
        .collect()
}

fn cell(v: Option<Option<f64>>, integer: bool) -> String {
    match v {
        None => "absent".into(),
        Some(v) => show_as(v, integer),
    }
}

fn change_cell(r: &Row) -> String {
    match r.change() {
        Some(0.0) => "0".into(),
        Some(d) => format!("{d:+.4}"),
        None => "-".into(),
    }
}

/// Renders the comparison; `names` label the two columns.
pub fn render(rows: &[Row], format: Format, names: (&str, &str)) -> String {
    match format {
        Format::Json => {
            let metrics: Vec<Json> = rows
                .iter()
                .map(|r| {
                    let v = |x: Option<Option<f64>>| match x {
                        None => json!("absent"),
                        Some(None) => Json::Null,
                        Some(Some(f)) => json!(f),
                    };
                    json!({"metric": r.metric, "a": v(r.a), "b": v(r.b), "change": r.change()})
                })
                .collect();
            let out = json!({"a": names.0, "b": names.1, "metrics": metrics});
            format!(
                "{}\n",
                serde_json::to_string_pretty(&out).unwrap_or_default()
            )
        }
        Format::Markdown => {
            let mut s = format!(
                "| metric | {} | {} | change |\n|---|---|---|---|\n",
                names.0, names.1
            );
            for r in rows {
                s.push_str(&format!(
                    "| {} | {} | {} | {} |\n",
                    r.metric,
                    cell(r.a, r.integer),
                    cell(r.b, r.integer),
                    change_cell(r)
                ));
            }
            s
        }
        Format::Table => {
            let table: Vec<[String; 4]> = std::iter::once([
                "metric".into(),
                names.0.into(),
                names.1.into(),
                "change".into(),
            ])
            .chain(rows.iter().map(|r| {
                [
                    r.metric.clone(),
                    cell(r.a, r.integer),
                    cell(r.b, r.integer),
                    change_cell(r),
                ]
            }))
            .collect();
            let mut width = [0usize; 4];
            for row in &table {
                for (w, c) in width.iter_mut().zip(row) {
                    *w = (*w).max(c.chars().count());
                }
            }
            let mut s = String::new();
            for row in &table {
                let line = format!(
                    "{:<w0$}  {:>w1$}  {:>w2$}  {:>w3$}",
                    row[0],
                    row[1],
                    row[2],
                    row[3],
                    w0 = width[0],
                    w1 = width[1],
                    w2 = width[2],
                    w3 = width[3]
                );
                s.push_str(line.trim_end());
                s.push('\n');
            }
            s
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn maps() -> (Flat, Flat) {
        let a = BTreeMap::from([
            (
                "policies.dqn.classification.accuracy".to_string(),
                Some(0.9),
            ),
            ("policies.dqn.classification.auc_macro".to_string(), None),
            ("policies.old.control.steps".to_string(), Some(10.0)),
        ]);
        let a = (
            a,
            BTreeSet::from(["policies.old.control.steps".to_string()]),
        );
        let b = BTreeMap::from([
            (
                "policies.dqn.classification.accuracy".to_string(),
                Some(0.95),
            ),
            (
                "policies.dqn.classification.auc_macro".to_string(),
                Some(0.9),
            ),
        ]);
        (a, (b, BTreeSet::new()))
    }

    #[test]
    fn rows_cover_both_reports_with_changes() {
        let (a, b) = maps();
        let r = rows(&a, &b);
        assert_eq!(r.len(), 3);
        assert!((r[0].change().unwrap() - 0.05).abs() < 1e-12);
        assert_eq!(r[1].change(), None);
        assert_eq!(r[2].b, None);
        let table = render(&r, Format::Table, ("A", "B"));
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(lines.len(), 4);
        assert!(
            lines[1].starts_with("policies.dqn.classification.accuracy")
                && lines[1].ends_with("+0.0500"),
            "{table}"
        );
        assert!(
            lines[3].contains("absent") && lines[3].contains(" 10 "),
            "{table}"
        );
        let md = render(&r, Format::Markdown, ("A", "B"));
        assert!(
            md.contains("| policies.dqn.classification.auc_macro | n/a | 0.900 | - |"),
            "{md}"
        );
        let js: Json = serde_json::from_str(&render(&r, Format::Json, ("A", "B"))).unwrap();
        assert_eq!(js["metrics"][1]["a"], Json::Null);
        assert_eq!(js["metrics"][2]["b"], json!("absent"));
    }
}
