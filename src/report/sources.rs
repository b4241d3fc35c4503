//! Which stage folders a report reads, found through the stage graph: its evaluate stage, and
//! upstream of it the train stages (logs), the render stage (test frames) and every stage's
//! manifest (provenance).

use crate::pipeline::{Pipeline, StageKind};
use crate::store::Outputs;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// One stage's name, kind and output folder.
#[derive(Debug, Clone, PartialEq)]
pub struct StageRef {
    pub name: String,
    pub kind: StageKind,
    pub dir: PathBuf,
}

/// The folders a report reads.
#[derive(Debug, Clone, PartialEq)]
pub struct Sources {
    /// The evaluate stage (`metrics.json`, `predictions.parquet`).
    pub evaluate: StageRef,
    /// Train stages upstream (their `episodes.csv`, `eval.csv`, `steps.csv`), in run order.
    pub trains: Vec<StageRef>,
    /// The render stage whose test split gives the sample frames: the one the evaluate stage
    /// reads directly, else the first upstream.
    pub render: Option<StageRef>,
    /// Every stage upstream of the report, in run order (for provenance).
    pub upstream: Vec<StageRef>,
}

/// The stages `start` reads, directly or through others, with `start` itself, in `order`.
pub(crate) fn upstream_of(
    order: &[String],
    deps: &BTreeMap<String, Vec<String>>,
    start: &[String],
) -> Vec<String> {
    let mut seen: BTreeSet<&str> = BTreeSet::new();
    let mut todo: Vec<&str> = start.iter().map(String::as_str).collect();
    while let Some(s) = todo.pop() {
        if seen.insert(s) {
            if let Some(inputs) = deps.get(s) {
                todo.extend(inputs.iter().map(String::as_str));
            }
        }
    }
    order
        .iter()
        .filter(|s| seen.contains(s.as_str()))
        .cloned()
        .collect()
}

impl Sources {
    /// Resolves the sources of a report that reads `inputs`, from a stage list of
    /// `(name, kind, inputs)` in run order; `dir` gives a stage's folder. Pure, so the rules
    /// are testable with any stage kinds.
    pub(crate) fn from_graph(
        stages: &[(String, StageKind, Vec<String>)],
        inputs: &[String],
        dir: impl Fn(&str) -> PathBuf,
    ) -> Result<Sources, String> {
        let order: Vec<String> = stages.iter().map(|s| s.0.clone()).collect();
        let deps: BTreeMap<String, Vec<String>> =
            stages.iter().map(|s| (s.0.clone(), s.2.clone())).collect();
        let kind: BTreeMap<&str, StageKind> = stages.iter().map(|s| (s.0.as_str(), s.1)).collect();
        let stage_ref = |name: &str| {
            kind.get(name).map(|&kind| StageRef {
                name: name.to_string(),
                kind,
                dir: dir(name),
            })
        };
        let evaluate = match inputs {
            [e] if kind.get(e.as_str()) == Some(&StageKind::Evaluate) => stage_ref(e),
            _ => None,
        }
        .ok_or("a report reads exactly one evaluate stage")?;
        let upstream: Vec<StageRef> = upstream_of(&order, &deps, inputs)
            .iter()
            .filter_map(|n| stage_ref(n))
            .collect();
        let of_kind = |k: StageKind| -> Vec<StageRef> {
            upstream.iter().filter(|s| s.kind == k).cloned().collect()
        };
        let renders = of_kind(StageKind::Render);
        let direct = deps.get(&evaluate.name).cloned().unwrap_or_default();
        let render = renders
            .iter()
            .find(|r| direct.contains(&r.name))
            .or_else(|| renders.first())
            .cloned();
        Ok(Sources {
            evaluate,
            trains: of_kind(StageKind::Train),
            render,
            upstream,
        })
    }

    /// The sources of the report stage that reads `inputs` in `pipeline`, under `root`.
    pub fn resolve(pipeline: &Pipeline, root: &Path, inputs: &[String]) -> Result<Sources, String> {
        let stages: Vec<(String, StageKind, Vec<String>)> = pipeline
            .order
            .iter()
            .filter_map(|n| {
                let s = pipeline.stage(n)?;
                Some((n.clone(), s.kind(), s.inputs().to_vec()))
            })
            .collect();
        let outputs = Outputs::new(root, &pipeline.config.name);
        Sources::from_graph(&stages, inputs, |n| outputs.stage(n))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(name: &str, kind: &str, inputs: &[&str]) -> (String, StageKind, Vec<String>) {
        (
            name.into(),
            StageKind::from_name(kind).unwrap(),
            inputs.iter().map(|i| i.to_string()).collect(),
        )
    }

    #[test]
    fn follows_the_graph_upstream_of_the_evaluate_stage() {
        let stages = vec![
            s("sim", "simulate", &[]),
            s("other_sim", "simulate", &[]),
            s("ren", "render", &["sim"]),
            s("ren2", "render", &["sim"]),
            s("dqn", "train", &["sim", "ren"]),
            s("tab", "train", &["sim", "ren2"]),
            s("eval", "evaluate", &["dqn", "tab", "ren"]),
            s("report", "report", &["eval"]),
        ];
        let src =
            Sources::from_graph(&stages, &["eval".to_string()], |n| PathBuf::from(n)).unwrap();
        assert_eq!(src.evaluate.dir, PathBuf::from("eval"));
        let names = |v: &[StageRef]| v.iter().map(|s| s.name.clone()).collect::<Vec<_>>();
        assert_eq!(names(&src.trains), ["dqn", "tab"]);
        assert_eq!(
            src.render.unwrap().name,
            "ren",
            "the render stage evaluate reads directly"
        );
        assert_eq!(
            names(&src.upstream),
            ["sim", "ren", "ren2", "dqn", "tab", "eval"]
        );
        assert!(Sources::from_graph(&stages, &["dqn".to_string()], |n| PathBuf::from(n)).is_err());
    }
}
