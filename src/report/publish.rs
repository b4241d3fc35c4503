//! `fovea publish`: a finished run's results copied into a folder meant to be committed
//! (`<dest>/<pipeline>/`: `metrics.json`, `predictions.parquet`, `report.md` and its figures;
//! not an evaluation's `robustness.parquet`, tens of MB, which stays with the run's outputs),
//! and the one results table over every published run (`<dest>.md`, e.g. `docs/results.md`).
//! The page is written from the copied `metrics.json` files alone, so it always says what the
//! files beside it say; nothing in it is typed by hand. A publication's `notes.md` is the one
//! file written by hand, and a new publication keeps it.

use super::figures::evaluation::PAPER;
use super::metrics::show;
use super::{ReportError, MARKDOWN, METRICS, PREDICTIONS};
use crate::dataset::atomic::write_file;
use crate::pipeline::{Pipeline, StageKind};
use crate::store::{Manifest, Outputs};
use serde_json::Value as Json;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Policy kinds in the order the table shows them.
const KIND_ORDER: [&str; 6] = [
    "dqn",
    "supervised",
    "tabular",
    "visual_servo",
    "random",
    "oracle",
];

/// The file a publication keeps from the folder it replaces: notes written there by hand.
const NOTES: &str = "notes.md";

/// Copies the results of `pipeline`'s report stage (outputs under `root`) into
/// `dest/<pipeline>/`, replacing an earlier publication of the same pipeline (its `notes.md`,
/// written by hand, is kept), then rewrites the results page `page` from every
/// `dest/*/metrics.json`. Returns the folder written.
///
/// Every file published is one its stage's manifest lists, with the recorded hash (checked on
/// the bytes copied), and all come from one run: the report's `metrics.json` is the evaluate
/// stage's (same hash), and `predictions.parquet` is listed by that same evaluate manifest,
/// whose stage hash `metrics.json` names. Whether that run is the pipeline's current one, and
/// keeping other runs out while copying, is the caller's (`engine::publish`). The folder is
/// built beside the old one and swapped in, so a failure leaves the old publication.
pub fn publish(
    pipeline: &Pipeline,
    root: &Path,
    dest: &Path,
    page: &Path,
) -> Result<PathBuf, ReportError> {
    let name = &pipeline.config.name;
    let outputs = Outputs::new(root, name);
    let files = published_files(pipeline, &outputs)?;
    let target = dest.join(name);
    let partial = dest.join(format!(".{name}.partial"));
    let old = dest.join(format!(".{name}.old"));
    recover_swap(&target, &old)?;
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| ReportError::io(&partial, e))?;
    }
    std::fs::create_dir_all(partial.join("figures")).map_err(|e| ReportError::io(&partial, e))?;
    for f in &files {
        let bytes = f.read()?;
        write_file(&partial.join(&f.name), &bytes)?;
    }
    let run = serde_json::to_string_pretty(&run_facts(pipeline, &outputs)?).map_err(|e| {
        ReportError::Input {
            path: partial.join(RUN),
            message: e.to_string(),
        }
    })?;
    write_file(&partial.join(RUN), run.as_bytes())?;
    let notes = target.join(NOTES);
    if notes.is_file() {
        let bytes = std::fs::read(&notes).map_err(|e| ReportError::io(&notes, e))?;
        write_file(&partial.join(NOTES), &bytes)?;
    }
    swap_in(&partial, &target, &old)?;
    write_page(dest, page, pipeline.source.parent())?;
    Ok(target)
}

/// Publishes a `training_seed` sweep into `dest/<base>/`: each variant's `metrics.json`,
/// `predictions.parquet` and `run.json` under `seeds/<variant>/` (checked as [`publish`]
/// checks one run), and the aggregate `seeds.json` of `seeds_dir`, accepted only if it names
/// exactly those `metrics.json` files by hash; `seeds.md` and its figures are drawn again
/// from the copied `seeds.json`. Whether the runs are current is the caller's.
pub fn publish_seeds(
    base: &str,
    variants: &[Pipeline],
    root: &Path,
    seeds_dir: &Path,
    dest: &Path,
    page: &Path,
) -> Result<PathBuf, ReportError> {
    let target = dest.join(base);
    let partial = dest.join(format!(".{base}.partial"));
    let old = dest.join(format!(".{base}.old"));
    recover_swap(&target, &old)?;
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| ReportError::io(&partial, e))?;
    }
    let summary_path = seeds_dir.join("seeds.json");
    let summary = std::fs::read(&summary_path).map_err(|e| ReportError::io(&summary_path, e))?;
    let json: Json = serde_json::from_slice(&summary).map_err(|e| ReportError::Input {
        path: summary_path.clone(),
        message: e.to_string(),
    })?;
    let named: Vec<(String, String)> = json["runs"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|r| (text_of(&r["variant"]), text_of(&r["metrics_blake3"])))
        .collect();
    let mut copied = Vec::new();
    for v in variants {
        let name = &v.config.name;
        let outputs = Outputs::new(root, name);
        let folder = partial.join("seeds").join(name);
        std::fs::create_dir_all(&folder).map_err(|e| ReportError::io(&folder, e))?;
        for f in published_files(v, &outputs)? {
            if f.name == METRICS || f.name == PREDICTIONS {
                if f.name == METRICS {
                    copied.push((name.clone(), f.blake3.clone()));
                }
                write_file(&folder.join(&f.name), &f.read()?)?;
            }
        }
        let run = serde_json::to_string_pretty(&run_facts(v, &outputs)?)
            .map_err(|e| ReportError::io(&folder, std::io::Error::other(e)))?;
        write_file(&folder.join(RUN), run.as_bytes())?;
    }
    if copied != named {
        return Err(ReportError::Input {
            path: summary_path,
            message: "not the aggregate of these variants' current metrics.json: run the \
                      sweep to the end again (fovea run), which rewrites it"
                .into(),
        });
    }
    write_file(&partial.join("seeds.json"), &summary)?;
    super::seeds::write(&partial)?;
    let notes = target.join(NOTES);
    if notes.is_file() {
        let bytes = std::fs::read(&notes).map_err(|e| ReportError::io(&notes, e))?;
        write_file(&partial.join(NOTES), &bytes)?;
    }
    swap_in(&partial, &target, &old)?;
    write_page(dest, page, variants.first().and_then(|v| v.source.parent()))?;
    Ok(target)
}

fn text_of(v: &Json) -> String {
    v.as_str().unwrap_or_default().to_string()
}

/// One file to publish: where it is, its name in the publication, and the BLAKE3 its stage's
/// manifest recorded.
struct Source {
    path: PathBuf,
    name: String,
    blake3: String,
}

impl Source {
    /// The file's bytes, refused unless they are the ones its manifest recorded.
    fn read(&self) -> Result<Vec<u8>, ReportError> {
        let bytes = std::fs::read(&self.path).map_err(|e| ReportError::io(&self.path, e))?;
        if blake3::hash(&bytes).to_hex().as_str() != self.blake3 {
            return Err(ReportError::Input {
                path: self.path.clone(),
                message: "changed since its stage recorded it: run the pipeline again".into(),
            });
        }
        Ok(bytes)
    }
}

/// The files of one run to publish (`report.md`, `metrics.json`, the figures, the evaluate
/// stage's `predictions.parquet`), each as its stage's manifest lists it; refused unless they
/// all come from one evaluate run (see [`publish`]).
fn published_files(pipeline: &Pipeline, outputs: &Outputs) -> Result<Vec<Source>, ReportError> {
    let name = &pipeline.config.name;
    let report_dir = outputs.report();
    let evaluate = pipeline
        .config
        .stages
        .iter()
        .find(|(_, s)| s.kind() == StageKind::Report)
        .and_then(|(_, s)| s.inputs().first().cloned())
        .ok_or_else(|| ReportError::Input {
            path: report_dir.clone(),
            message: format!("pipeline {name} has no report stage to publish"),
        })?;
    let eval_dir = outputs.stage(&evaluate);
    let report = finished(&report_dir)?;
    let eval = finished(&eval_dir)?;
    let listed = |m: &Manifest, dir: &Path, file: &str| -> Result<Source, ReportError> {
        let blake3 = m
            .hashes
            .get(file)
            .cloned()
            .ok_or_else(|| ReportError::Input {
                path: dir.join(file),
                message: "missing: run the pipeline to its report stage first".into(),
            })?;
        Ok(Source {
            path: dir.join(file),
            name: file.to_string(),
            blake3,
        })
    };
    let metrics = listed(&report, &report_dir, METRICS)?;
    let mixed = |message: String| {
        ReportError::Input {
        path: report_dir.join(METRICS),
        message: format!("{message}: the report and the evaluate stage are of different runs (run the pipeline to its report stage)"),
    }
    };
    if listed(&eval, &eval_dir, METRICS)?.blake3 != metrics.blake3 {
        return Err(mixed(format!("not the {evaluate} stage's {METRICS}")));
    }
    let metrics_json: Json =
        serde_json::from_slice(&metrics.read()?).map_err(|e| ReportError::Input {
            path: metrics.path.clone(),
            message: format!("not JSON: {e}"),
        })?;
    if metrics_json.get("stage_hash").and_then(Json::as_str) != Some(eval.stage_hash.as_str()) {
        return Err(mixed(format!(
            "its stage_hash is not the {evaluate} stage's"
        )));
    }
    let mut files = vec![
        listed(&report, &report_dir, MARKDOWN)?,
        metrics,
        listed(&eval, &eval_dir, PREDICTIONS)?,
    ];
    for (file, _) in &report.files {
        let is_figure = file
            .strip_prefix("figures/")
            .is_some_and(|f| !f.contains('/'));
        if is_figure {
            files.push(listed(&report, &report_dir, file)?);
        }
    }
    Ok(files)
}

/// The manifest of a finished stage folder, or why there is nothing to publish.
fn finished(dir: &Path) -> Result<Manifest, ReportError> {
    Manifest::read(dir).map_err(|e| ReportError::Input {
        path: dir.to_path_buf(),
        message: format!("not a finished stage ({e}): run the pipeline to its report stage first"),
    })
}

/// Puts back a publication that a kill in [`swap_in`] left parked at `old`, or removes a stale
/// parked one.
fn recover_swap(target: &Path, old: &Path) -> Result<(), ReportError> {
    if !old.exists() {
        return Ok(());
    }
    if target.exists() {
        std::fs::remove_dir_all(old).map_err(|e| ReportError::io(old, e))
    } else {
        std::fs::rename(old, target).map_err(|e| ReportError::io(old, e))
    }
}

/// Moves the finished folder `partial` to `target`: the earlier publication is parked at
/// `old` (renamed, so `target` is never a half-written folder), then removed.
fn swap_in(partial: &Path, target: &Path, old: &Path) -> Result<(), ReportError> {
    let parent = target.parent().unwrap_or(Path::new("."));
    if target.exists() {
        std::fs::rename(target, old).map_err(|e| ReportError::io(target, e))?;
        if let Err(e) = std::fs::rename(partial, target) {
            // Put the earlier publication back rather than leave none.
            let _ = std::fs::rename(old, target);
            return Err(ReportError::io(partial, e));
        }
        std::fs::remove_dir_all(old).map_err(|e| ReportError::io(old, e))?;
    } else {
        std::fs::rename(partial, target).map_err(|e| ReportError::io(target, e))?;
    }
    Ok(crate::dataset::atomic::sync_dir(parent)?)
}

/// The published folder's file of facts about the run that `metrics.json` does not hold.
const RUN: &str = "run.json";

/// What the results page says of a run beside its figures: the pipeline's `description`, and
/// each train stage's agent, network precision (as it ran: bf16 on AMX or fp32) and wall time,
/// from the stage manifests (absent when a stage was not run); the training seed; and every
/// opening of the pipeline's sealed test in its ledger (`store::ledger`), so the page can say
/// how often the test was looked at.
fn run_facts(pipeline: &Pipeline, outputs: &Outputs) -> Result<Json, ReportError> {
    let mut train = serde_json::Map::new();
    for (name, stage) in &pipeline.config.stages {
        let crate::pipeline::config::StageConfig::Train(t) = stage else {
            continue;
        };
        let Ok(m) = crate::store::Manifest::read(&outputs.stage(name)) else {
            continue;
        };
        train.insert(
            name.clone(),
            serde_json::json!({
                "agent": t.agent.name(),
                "precision": m.train.precision,
                "wall_s": m.wall_s,
            }),
        );
    }
    let ledger = outputs.test_ledger();
    let openings = crate::store::ledger::read(&ledger)?;
    let mut facts = serde_json::json!({
        "description": pipeline.config.description,
        "train": train,
        "test_openings": openings,
    });
    if let Some(t) = pipeline.config.training_seed {
        facts["training_seed"] = t.into();
    }
    Ok(facts)
}

/// One published run: its folder's name, `metrics.json` and `run.json` (older publications
/// have none).
pub(crate) struct Published {
    pub name: String,
    pub metrics: Json,
    pub run: Option<Json>,
}

/// Rewrites `page` from every `dest/*/metrics.json`, runs in name order.
///
/// A run published before `run.json` existed has none; its description is then taken from the
/// pipeline file of the same name in `pipelines` (the folder of the pipeline being published),
/// when there is one that loads.
pub(crate) fn write_page(
    dest: &Path,
    page: &Path,
    pipelines: Option<&Path>,
) -> Result<(), ReportError> {
    let mut runs: Vec<Published> = Vec::new();
    for (d, name, json) in publications(dest, METRICS)? {
        let run = std::fs::read_to_string(d.join(RUN))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .or_else(|| {
                let file = pipelines?.join(format!("{name}.yaml"));
                let description = crate::pipeline::load(&file).ok()?.config.description?;
                Some(serde_json::json!({ "description": description }))
            });
        runs.push(Published {
            name,
            metrics: json,
            run,
        });
    }
    let rel = dest
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "results".into());
    let mut text = results_page(&runs, &rel);
    text.push_str(&seeds_sections(dest, &rel)?);
    write_file(page, text.as_bytes())?;
    Ok(())
}

/// The results page's part on each published seeds sweep (`dest/*/seeds.json`): each policy's
/// IQM of strict accuracy and centring error over (seed, scene) runs with its interval, and
/// the probability that each learned policy improves on the servo.
fn seeds_sections(dest: &Path, folder: &str) -> Result<String, ReportError> {
    let mut s = String::new();
    for (_, name, j) in publications(dest, "seeds.json")? {
        s.push_str(&seeds_section(&j, &name, folder));
    }
    Ok(s)
}

/// Every publication in `dest` holding `file` (not one being built or replaced,
/// `.<name>.partial`, `.<name>.old`), in name order: its folder, name and `file` parsed.
fn publications(dest: &Path, file: &str) -> Result<Vec<(PathBuf, String, Json)>, ReportError> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(dest)
        .map_err(|e| ReportError::io(dest, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            !p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with('.'))
        })
        .filter(|p| p.join(file).is_file())
        .collect();
    dirs.sort();
    let mut out = Vec::with_capacity(dirs.len());
    for d in dirs {
        let json = read_json(&d.join(file))?;
        let name = d
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        out.push((d, name, json));
    }
    Ok(out)
}

/// A JSON file, parsed.
pub(crate) fn read_json(path: &Path) -> Result<Json, ReportError> {
    let bytes = std::fs::read(path).map_err(|e| ReportError::io(path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| ReportError::Input {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

fn seeds_section(j: &Json, name: &str, folder: &str) -> String {
    let runs = j["runs"].as_array().map_or(0, Vec::len);
    let mut s = format!(
        "\n## {name}: {runs} training seeds\n\nInterquartile mean over every (seed, scene) \
         run, with its 95% stratified-bootstrap interval over seeds and scenes; P(> servo): \
         rliable's probability that a random training of the policy beats the servo on a random \
         scene, with its interval. [The seeds page]({folder}/{name}/seeds.md) has the means, \
         the per-seed table and the performance profiles.\n\n\
         | policy | trained | IQM strict accuracy, % | IQM centring error, um | P(> servo), accuracy | P(> servo), centring error |\n|---|---|---|---|---|---|\n"
    );
    let (acc, err) = (
        &j["metrics"]["strict_accuracy"],
        &j["metrics"]["centring_error_mm"],
    );
    let iqm = |m: &Json, p: &str, scale: f64| {
        let r = &m["policies"][p]["runs"];
        match (
            r["iqm"].as_f64(),
            r["iqm_ci"][0].as_f64(),
            r["iqm_ci"][1].as_f64(),
        ) {
            (Some(v), Some(lo), Some(hi)) => {
                format!("{:.1} [{:.1}, {:.1}]", v * scale, lo * scale, hi * scale)
            }
            _ => "n/a".into(),
        }
    };
    let servo = acc["policies"]
        .as_object()
        .and_then(|p| p.iter().find(|(_, v)| v["kind"] == "visual_servo"))
        .map(|(n, _)| n.clone());
    let beats = |m: &Json, p: &str| {
        let imp = servo
            .as_ref()
            .map(|sv| &m["probability_of_improvement"][p][sv]);
        match imp.map(|i| (i["p"].as_f64(), i["ci"][0].as_f64(), i["ci"][1].as_f64())) {
            Some((Some(v), Some(lo), Some(hi))) => format!("{v:.3} [{lo:.3}, {hi:.3}]"),
            _ => "n/a".into(),
        }
    };
    for (p, v) in acc["policies"].as_object().into_iter().flatten() {
        let trained = if v["trained"].as_bool() == Some(true) {
            "yes"
        } else {
            "no"
        };
        let _ = writeln!(
            s,
            "| {p} | {trained} | {} | {} | {} | {} |",
            iqm(acc, p, 100.0),
            iqm(err, p, 1000.0),
            beats(acc, p),
            beats(err, p)
        );
    }
    s
}

fn num(v: Option<&Json>) -> Option<f64> {
    v.and_then(Json::as_f64)
}

fn ci(block: &Json, key: &str) -> Option<[f64; 2]> {
    let c = block.get("ci95")?.get(key)?.as_array()?;
    Some([c.first()?.as_f64()?, c.get(1)?.as_f64()?])
}

fn cell(v: Option<f64>, ci: Option<[f64; 2]>, digits: usize) -> String {
    match (v, ci) {
        (Some(v), Some([lo, hi])) => format!("{v:.digits$} [{lo:.digits$}, {hi:.digits$}]"),
        (Some(v), None) => format!("{v:.digits$}"),
        _ => "n/a".into(),
    }
}

/// One table row of a classification block plus the control figures.
fn row(label: &str, class: &Json, control: Option<&Json>, open: Option<&Json>) -> String {
    let c = |k: &str| cell(num(class.get(k)), ci(class, k), 3);
    let (err, lost) = match control {
        Some(ctl) => (
            cell(
                num(ctl.get("centring_error_mm_budget_mean")),
                ci(ctl, "centring_error_mm_budget_mean"),
                3,
            ),
            num(ctl.get("episodes_lost"))
                .map(|v| format!("{v:.0}"))
                .unwrap_or_else(|| "n/a".into()),
        ),
        None => ("n/a".into(), "n/a".into()),
    };
    let open = open
        .map(|o| cell(num(o.get("accuracy")), ci(o, "accuracy"), 3))
        .unwrap_or_else(|| "n/a".into());
    format!(
        "| {label} | {} | {} | {} | {} | {} | {open} | {err} | {lost} |\n",
        c("accuracy"),
        c("precision_macro"),
        c("recall_macro"),
        c("f1_macro"),
        c("auc_macro"),
    )
}

/// What the page says of a run after its figures, from its `run.json`: the description, then
/// `Trained: <stage> (<agent>, <precision>, <n> min wall time), ...` for its networks.
fn about_run(facts: &Json) -> String {
    let mut s = facts
        .get("description")
        .and_then(Json::as_str)
        .map_or_else(String::new, |d| format!(" {d}"));
    let trained: Vec<String> = facts
        .get("train")
        .and_then(Json::as_object)
        .into_iter()
        .flatten()
        .filter_map(|(stage, x)| {
            let agent = x.get("agent")?.as_str()?;
            if agent == "tabular" {
                return None;
            }
            let precision = x.get("precision").and_then(Json::as_str).unwrap_or("?");
            let wall = x
                .get("wall_s")
                .and_then(Json::as_f64)
                .map_or_else(String::new, |w| format!(", {:.0} min wall time", w / 60.0));
            Some(format!("{stage} ({agent}, {precision}{wall})"))
        })
        .collect();
    if !trained.is_empty() {
        let _ = write!(s, " Trained: {}.", trained.join(", "));
    }
    if let Some(openings) = facts.get("test_openings").and_then(Json::as_array) {
        let _ = write!(s, " {}", test_openings_sentence(openings.len()));
    }
    s
}

/// How often the sealed test was opened, from the ledger entries in `run.json`.
fn test_openings_sentence(n: usize) -> String {
    match n {
        0 => "No test opening is recorded (the evaluation ran before the test ledger).".to_string(),
        1 => "The test was opened once (run.json).".to_string(),
        n => format!("The test was opened {n} times (run.json lists each, with its settings)."),
    }
}

/// What the page says of a run's visual servo, from its `metrics.json`: how well its detector
/// located the marker and what its law was calibrated on, or, for a run published before the
/// detector fitted the marker's ellipse (no `marker_localisation`), that it used the earlier
/// one. Empty when the run has no visual servo.
fn about_servo(m: &Json) -> String {
    let has_servo = m
        .get("policies")
        .and_then(Json::as_object)
        .is_some_and(|p| {
            p.values()
                .any(|x| x.get("kind").and_then(Json::as_str) == Some("visual_servo"))
        });
    if !has_servo {
        return String::new();
    }
    let Some(l) = m.get("marker_localisation") else {
        return " Its visual servo was measured with the earlier detector (the centroid of the \
                marker's pixels, which the shaft biases, and the nominal uncalibrated law): no \
                marker localisation is recorded."
            .into();
    };
    let px = |k: &str| num(l.get(k).and_then(|e| e.get("mean")));
    let mut s = format!(
        " Its visual servo located the marker {} px from the exact label on average (ellipse \
         fit; the pixels' centroid: {} px)",
        show(px("error_px")),
        show(px("centroid_error_px")),
    );
    match m.get("servo_calibration").filter(|c| !c.is_null()) {
        Some(c) => {
            let n = num(c.get("calibration_frames")).map_or("?".into(), |n| format!("{n:.0}"));
            let _ = write!(s, ", with its law calibrated on {n} train-split frames.");
        }
        None => s.push_str(", with the nominal law (no calibration)."),
    }
    s
}

/// The results page: the paper's claim, then every published run's policies.
pub(crate) fn results_page(runs: &[Published], folder: &str) -> String {
    let mut s = String::new();
    s.push_str("# Results\n\n");
    let _ = write!(
        s,
        "Written by `fovea publish` (`make results`) from the `metrics.json` of each run in \
         `{folder}/` beside this page; do not edit by hand. "
    );
    s.push_str(
        "Each run's `report.md` defines every metric.\n\n\
         Closed loop: every policy plays the same held-out test scenes; its classification is \
         over the states it visited itself. Open loop: every policy labels the same render test \
         split, the like-for-like comparison. Label: the oracle's action (the move that brings \
         the field-of-view centre closest to the marker). Macro means are unweighted over the \
         actions; AUC ranks each action's margin `q_k - max_{j!=k} q_j` one-vs-rest (a run \
         evaluated since `auc_not_applicable` exists leaves it n/a where every action's score \
         takes at most two values, the servo's and the oracle's one-hot choices and the random \
         policy's constant, which it would rank by score type, not by policy). Intervals \
         are 95% episode-bootstrap intervals. Centring error: Eq. 8's distance over the whole \
         step budget (a step never played after losing the marker counts at the distance where \
         it was lost). A run is reproducible from its pipeline and seed on a machine with the \
         same thread count and network precision (bf16 on Intel AMX, else fp32; listed under \
         each run where its publication recorded it).\n\n",
    );
    s.push_str("| run, policy | accuracy | macro precision | macro recall | macro F1 | macro AUC | open-loop accuracy | centring error, mm | episodes lost |\n");
    s.push_str("|---|---|---|---|---|---|---|---|---|\n");
    let paper: Vec<String> = PAPER.iter().map(|(_, _, v)| format!("{v:.3}")).collect();
    let _ = writeln!(
        s,
        "| the paper (claimed; label, split and averaging not stated) | {} | n/a | n/a | n/a |",
        paper.join(" | ")
    );
    for Published {
        name: run,
        metrics: m,
        ..
    } in runs
    {
        let Some(policies) = m.get("policies").and_then(Json::as_object) else {
            continue;
        };
        let eps_um = num(m.get("near_optimal").and_then(|n| n.get("epsilon_mm"))).map(|e| e * 1e3);
        let mut named: Vec<(&String, &Json)> = policies.iter().collect();
        named.sort_by_key(|(n, p)| {
            let kind = p.get("kind").and_then(Json::as_str).unwrap_or("");
            (
                KIND_ORDER
                    .iter()
                    .position(|k| *k == kind)
                    .unwrap_or(KIND_ORDER.len()),
                n.to_string(),
            )
        });
        for (name, p) in named {
            let open = m.get("open_loop").and_then(|o| o.get(name));
            let control = p.get("control");
            if let Some(class) = p.get("classification") {
                let label = format!("{run}, {name} (strict)");
                s.push_str(&row(
                    &label,
                    class,
                    control,
                    open.and_then(|o| o.get("classification")),
                ));
            }
            let learned = matches!(
                p.get("kind").and_then(Json::as_str),
                Some("dqn" | "supervised")
            );
            if let (true, Some(class)) = (learned, p.get("classification_near_optimal")) {
                let label = match eps_um {
                    Some(e) => format!("{run}, {name} (near-optimal, eps = {e:.0} um)"),
                    None => format!("{run}, {name} (near-optimal)"),
                };
                s.push_str(&row(
                    &label,
                    class,
                    control,
                    open.and_then(|o| o.get("classification_near_optimal")),
                ));
            }
        }
    }
    s.push('\n');
    for Published {
        name: run,
        metrics: m,
        run: facts,
    } in runs
    {
        let about = facts.as_ref().map_or_else(String::new, about_run) + &about_servo(m);
        let _ = writeln!(
            s,
            "- `{folder}/{run}/`: pipeline {}, seed {}, fovea {}, {} test scenes of {} steps; \
             [report]({folder}/{run}/report.md).{about}",
            m.get("pipeline").and_then(Json::as_str).unwrap_or("?"),
            m.get("seed").map(|v| v.to_string()).unwrap_or_default(),
            m.get("fovea_version").and_then(Json::as_str).unwrap_or("?"),
            m.get("test_scenes")
                .and_then(|t| t.get("episodes"))
                .map(|v| v.to_string())
                .unwrap_or_default(),
            m.get("test_scenes")
                .and_then(|t| t.get("steps_per_episode"))
                .map(|v| v.to_string())
                .unwrap_or_default(),
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn the_page_lists_the_paper_then_each_policy_with_intervals() {
        let class = json!({"accuracy": 0.9, "precision_macro": 0.8, "recall_macro": 0.7,
            "f1_macro": 0.75, "auc_macro": 0.99, "ci95": {"accuracy": [0.85, 0.95]}});
        let m = json!({
            "pipeline": "paper", "seed": 2024, "fovea_version": "0.1.0",
            "test_scenes": {"episodes": 30, "steps_per_episode": 100},
            "near_optimal": {"epsilon_mm": 0.01},
            "policies": {
                "oracle": {"kind": "oracle", "classification": class.clone()},
                "dqn": {"kind": "dqn", "classification": class.clone(),
                        "classification_near_optimal": class.clone(),
                        "control": {"centring_error_mm_budget_mean": 0.3, "episodes_lost": 0,
                                    "ci95": {"centring_error_mm_budget_mean": [0.25, 0.35]}}},
            },
            "open_loop": {"dqn": {"classification": {"accuracy": 0.8}}},
        });
        let run = json!({"description": "The paper's recipe.",
                         "train": {"train": {"agent": "dqn", "precision": "bf16", "wall_s": 600.0},
                                   "tabular": {"agent": "tabular", "precision": null}}});
        let page = results_page(
            &[Published {
                name: "paper".into(),
                metrics: m,
                run: Some(run),
            }],
            "results",
        );
        assert!(
            page.contains("[report](results/paper/report.md). The paper's recipe. Trained: train (dqn, bf16, 10 min wall time)."),
            "{page}"
        );
        let lines: Vec<&str> = page.lines().filter(|l| l.starts_with("| ")).collect();
        assert!(lines[1].starts_with("| the paper (claimed"), "{page}");
        assert!(lines[1].contains("0.950 | 0.970 | 0.960 | 0.965 | 0.950"));
        // The DQN before the oracle, strict then near-optimal; the oracle gets no
        // near-optimal row.
        assert!(lines[2].starts_with("| paper, dqn (strict) | 0.900 [0.850, 0.950] | 0.800 |"));
        assert!(
            lines[2].ends_with("| 0.800 | 0.300 [0.250, 0.350] | 0 |"),
            "{}",
            lines[2]
        );
        assert!(lines[3].starts_with("| paper, dqn (near-optimal, eps = 10 um)"));
        assert!(lines[4].starts_with("| paper, oracle (strict)"));
        assert_eq!(lines.len(), 5);
    }

    #[test]
    fn the_page_says_how_each_runs_servo_located_the_marker() {
        let servo = json!({"servo": {"kind": "visual_servo"}});
        assert_eq!(
            about_servo(&json!({"policies": {"o": {"kind": "oracle"}}})),
            ""
        );
        assert!(about_servo(&json!({"policies": servo})).contains("earlier detector"));
        let m = json!({
            "policies": servo,
            "marker_localisation": {"error_px": {"mean": 0.1}, "centroid_error_px": {"mean": 1.78}},
            "servo_calibration": {"calibration_frames": 7140},
        });
        assert_eq!(
            about_servo(&m),
            " Its visual servo located the marker 0.100 px from the exact label on average \
             (ellipse fit; the pixels' centroid: 1.780 px), with its law calibrated on 7140 \
             train-split frames."
        );
    }
}
