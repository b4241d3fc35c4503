//! The evaluate stage's `metrics.json`, read side (keys as in the evaluate contract): a typed
//! view of the parts the figures draw (actions, confusion matrices, ROC curves), and every
//! numeric metric flattened to a dotted key for the tables and `fovea diff`, so that a metric
//! the evaluate stage adds shows up without a change here.

use serde::Deserialize;
use serde_json::Value as Json;
use std::collections::{BTreeMap, BTreeSet};

/// The parts of `metrics.json` the report reads by name. Unknown keys are allowed: other
/// tools and later versions may add to the file.
#[derive(Debug, Clone, Default, Deserialize)]
pub(crate) struct Metrics {
    #[serde(default)]
    pub actions: Vec<String>,
    /// One sentence saying what the label (the oracle action) is.
    #[serde(default)]
    pub label: Option<String>,
    /// One-sentence definitions by metric key.
    #[serde(default)]
    pub definitions: BTreeMap<String, String>,
    #[serde(default)]
    pub policies: BTreeMap<String, Policy>,
    #[serde(default)]
    pub open_loop: BTreeMap<String, OpenLoop>,
}

#[derive(Debug, Clone, Default, Deserialize)]
pub(crate) struct Policy {
    #[serde(default)]
    pub kind: String,
    #[serde(default)]
    pub classification: Option<Classification>,
}

#[derive(Debug, Clone, Default, Deserialize)]
pub(crate) struct OpenLoop {
    #[serde(default)]
    pub classification: Option<Classification>,
}

#[derive(Debug, Clone, Default, Deserialize)]
pub(crate) struct Classification {
    #[serde(default)]
    pub accuracy: Option<f64>,
    #[serde(default)]
    pub precision_macro: Option<f64>,
    #[serde(default)]
    pub recall_macro: Option<f64>,
    #[serde(default)]
    pub f1_macro: Option<f64>,
    #[serde(default)]
    pub auc_macro: Option<f64>,
    #[serde(default)]
    pub per_action: BTreeMap<String, PerAction>,
    /// Rows: oracle label; columns: chosen action; counts.
    #[serde(default)]
    pub confusion: Vec<Vec<f64>>,
    /// Per action; null where the curve is undefined (the action never the label, or always).
    #[serde(default)]
    pub roc: BTreeMap<String, Option<Roc>>,
}

#[derive(Debug, Clone, Default, Deserialize)]
pub(crate) struct PerAction {
    #[serde(default)]
    pub auc: Option<f64>,
}

#[derive(Debug, Clone, Default, Deserialize)]
pub(crate) struct Roc {
    pub fpr: Vec<f64>,
    pub tpr: Vec<f64>,
}

impl Metrics {
    pub(crate) fn parse(raw: &Json) -> Result<Metrics, serde_json::Error> {
        Metrics::deserialize(raw)
    }

    /// The policy the per-policy figures show: `wanted` if given, else the first `dqn` policy
    /// by name, else the first policy by name.
    pub(crate) fn primary<'a>(&'a self, wanted: Option<&'a str>) -> Option<&'a str> {
        if let Some(w) = wanted {
            return self.policies.contains_key(w).then_some(w);
        }
        self.first_of_kind("dqn")
            .or_else(|| self.policies.keys().next().map(String::as_str))
    }

    /// The first policy (by name) of `kind` (`dqn`, `supervised`, `oracle`, ...).
    pub(crate) fn first_of_kind(&self, kind: &str) -> Option<&str> {
        self.policies
            .iter()
            .find(|(_, p)| p.kind == kind)
            .map(|(n, _)| n.as_str())
    }

    /// The definition of a metric, looked up by its full key within a policy
    /// (`classification.accuracy`) and then by its last part (`accuracy`).
    pub(crate) fn definition(&self, key: &str) -> Option<&str> {
        let last = key.rsplit('.').next().unwrap_or(key);
        self.definitions
            .get(key)
            .or_else(|| self.definitions.get(last))
            .map(String::as_str)
    }
}

/// Sub-trees of `metrics.json` that hold metrics (the rest is provenance).
const METRIC_ROOTS: [&str; 4] = ["policies", "open_loop", "test_scenes", "paired_differences"];

/// Keys whose values are not single metrics: curves, matrices, intervals (shown beside their
/// metric), and text.
const NOT_METRICS: [&str; 4] = ["confusion", "roc", "ci95", "definitions"];

/// Every numeric metric as `dotted.key -> value` (None where the file has null, e.g. an AUC
/// that is undefined), in key order.
pub(crate) fn flatten(raw: &Json) -> BTreeMap<String, Option<f64>> {
    leaves(raw)
        .into_iter()
        .map(|(k, v)| (k, v.map(|n| n.0)))
        .collect()
}

/// The keys of [`flatten`] whose values the file writes as whole numbers (counts), which the
/// tables print without decimals.
pub(crate) fn integer_keys(raw: &Json) -> BTreeSet<String> {
    leaves(raw)
        .into_iter()
        .filter(|(_, v)| v.is_some_and(|n| n.1))
        .map(|(k, _)| k)
        .collect()
}

/// Numeric leaves under the metric roots: (value, written as an integer).
fn leaves(raw: &Json) -> BTreeMap<String, Option<(f64, bool)>> {
    fn walk(v: &Json, key: &str, out: &mut BTreeMap<String, Option<(f64, bool)>>) {
        match v {
            Json::Object(map) => {
                for (k, v) in map {
                    if NOT_METRICS.contains(&k.as_str()) {
                        continue;
                    }
                    walk(v, &format!("{key}.{k}"), out);
                }
            }
            Json::Number(n) => {
                let integer = n.is_u64() || n.is_i64();
                out.insert(key.to_string(), n.as_f64().map(|x| (x, integer)));
            }
            Json::Null => {
                out.insert(key.to_string(), None);
            }
            _ => {}
        }
    }
    let mut out = BTreeMap::new();
    for root in METRIC_ROOTS {
        if let Some(v) = raw.get(root) {
            walk(v, root, &mut out);
        }
    }
    out
}

/// The 95% interval of the metric at `policies.<p>.<section>.<key>`, from the section's
/// `ci95` map, when the file has one.
pub(crate) fn interval(raw: &Json, policy: &str, section: &str, key: &str) -> Option<(f64, f64)> {
    let pair = raw
        .get("policies")?
        .get(policy)?
        .get(section)?
        .get("ci95")?
        .get(key)?
        .as_array()?;
    match pair.as_slice() {
        [lo, hi] => Some((lo.as_f64()?, hi.as_f64()?)),
        _ => None,
    }
}

/// A metric value as the tables print it: counts whole, others to 3 decimals (1 above 100).
pub(crate) fn show_as(v: Option<f64>, integer: bool) -> String {
    match v {
        None => "n/a".to_string(),
        Some(x) if !x.is_finite() => x.to_string(),
        Some(x) if integer => format!("{x:.0}"),
        Some(x) if x.abs() >= 100.0 => format!("{x:.1}"),
        Some(x) => format!("{x:.3}"),
    }
}

/// [`show_as`] for a value that is not a count.
pub(crate) fn show(v: Option<f64>) -> String {
    show_as(v, false)
}

/// A p-value as a reader expects it: three decimals down to 0.001, then scientific
/// (`4.2e-5`).
pub(crate) fn p_value(p: f64) -> String {
    if p >= 0.001 {
        format!("{p:.3}")
    } else {
        format!("{p:.1e}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn sample() -> Json {
        json!({
            "seed": 7,
            "actions": ["a", "b"],
            "definitions": {"accuracy": "share of frames where the chosen action is the label"},
            "policies": {
                "random": {"kind": "random", "classification": {"accuracy": 0.5, "auc_macro": null,
                    "confusion": [[1, 1], [1, 1]]}},
                "dqn": {"kind": "dqn", "classification": {"accuracy": 0.9, "frames": 10,
                    "roc": {"a": {"fpr": [0, 1], "tpr": [0, 1]}, "b": null}},
                    "control": {"in_view_fraction": 0.99, "ci95": {"in_view_fraction": [0.97, 1.0]}}}
            }
        })
    }

    #[test]
    fn flattens_numeric_metrics_only() {
        let flat = flatten(&sample());
        let keys: Vec<&str> = flat.keys().map(String::as_str).collect();
        assert_eq!(
            keys,
            vec![
                "policies.dqn.classification.accuracy",
                "policies.dqn.classification.frames",
                "policies.dqn.control.in_view_fraction",
                "policies.random.classification.accuracy",
                "policies.random.classification.auc_macro",
            ]
        );
        assert_eq!(flat["policies.random.classification.auc_macro"], None);
        let ints = integer_keys(&sample());
        assert_eq!(
            ints.into_iter().collect::<Vec<_>>(),
            vec!["policies.dqn.classification.frames"]
        );
        assert_eq!(
            interval(&sample(), "dqn", "control", "in_view_fraction"),
            Some((0.97, 1.0))
        );
        assert_eq!(interval(&sample(), "dqn", "control", "nope"), None);
    }

    #[test]
    fn picks_the_primary_policy_and_definitions() {
        let m = Metrics::parse(&sample()).unwrap();
        assert_eq!(m.primary(None), Some("dqn"));
        assert_eq!(m.primary(Some("random")), Some("random"));
        assert_eq!(m.primary(Some("nope")), None);
        assert!(m.definition("classification.accuracy").is_some());
        assert_eq!(
            m.policies["random"]
                .classification
                .as_ref()
                .unwrap()
                .confusion
                .len(),
            2
        );
    }

    #[test]
    fn shows_numbers() {
        assert_eq!(show_as(Some(720.0), true), "720");
        assert_eq!(show(Some(1.0)), "1.000");
        assert_eq!(show(Some(0.96543)), "0.965");
        assert_eq!(show(Some(123.456)), "123.5");
        assert_eq!(show(None), "n/a");
    }
}
