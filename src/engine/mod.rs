//! The pipeline engine around the stages: which stages need to run, running them, and what is
//! recorded afterwards.
//!
//! - **Caching by content** ([`key`], [`lock`], [`hash`]): a stage is skipped when its key (kind,
//!   resolved parameters, seed, fovea version, its inputs' output digests) matches the lock file
//!   and its recorded outputs are present and unchanged; otherwise the run says why it runs.
//! - **Partial runs** ([`Selection`], [`Force`]): `--only`, `--from`, `--until`, `--force`.
//! - **Sweeps**: a `matrix:` block's variants (`pipeline::overrides::variants`) run as one
//!   graph, each variant with its own outputs; [`table`] compares them afterwards.
//! - **Parallel stages**: every stage whose inputs are ready runs at once, all on the one
//!   rayon pool of `threads` workers (stages put their work on that pool, so it is never
//!   oversubscribed); a stage reads only finished inputs, so results do not depend on timing.
//! - **Shards** ([`crate::store::Shard`], [`merge`]): `--shard K/N` makes a slice of the
//!   dataset stages.
//! - **Publishing** ([`publish`]): a run's results copied out only when they are current, under
//!   the run lock.
//! - **Safety** ([`runlock`]): one run per pipeline at a time. Outputs are swapped in whole
//!   (`crate::store`), the lock file is rewritten atomically after each stage, and a stage
//!   folder whose manifest carries the expected key counts as finished even if a kill came
//!   before the lock file was updated; so a killed run is resumed by running again.

pub(crate) mod hash;
pub(crate) mod key;
pub mod lock;
pub mod merge;
pub mod publish;
pub mod runlock;
pub mod submit;
pub mod table;

mod exec;
mod plan;

use exec::waves;
use plan::Engine;

use crate::pipeline::overrides::OverrideError;
use crate::pipeline::Pipeline;
use crate::stage::{StageContext, StageError, StageSummary};
use crate::store::{self, Manifest, Shard};
use hash::HashCache;
use key::Expected;
use lock::{FileRecord, LockEntry, LockError, LockFile, OutputRecord};
use runlock::RunLockError;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// Which stages a run considers (the others keep their outputs as they are).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Selection {
    /// Only these stages (`--only`, repeatable).
    pub only: Vec<String>,
    /// This stage and every stage that depends on it (`--from`).
    pub from: Option<String>,
    /// This stage and every stage it depends on (`--until`).
    pub until: Option<String>,
}

/// Stages to run whether or not they are up to date (`--force`, `--force=STAGE`).
#[derive(Debug, Clone, Default, PartialEq)]
pub enum Force {
    #[default]
    None,
    /// Every selected stage.
    All,
    /// This stage only.
    Stage(String),
}

/// How to run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Output root: `<root>/datasets/<pipeline>/<stage>/`.
    pub root: PathBuf,
    pub quiet: bool,
    /// Print each stage's decision (`render: up to date`, `train: ... changed`).
    pub verbose: bool,
    /// Let every stage replace folders holding files fovea did not write (forced stages may
    /// always).
    pub replace_foreign: bool,
    /// The lock file; None: no caching, every selected stage runs and nothing is recorded.
    pub lock_path: Option<PathBuf>,
    pub selection: Selection,
    pub force: Force,
    pub shard: Option<Shard>,
    /// Wait for another run of the same pipeline to finish instead of refusing.
    pub wait: bool,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            root: PathBuf::from("."),
            quiet: true,
            verbose: false,
            replace_foreign: false,
            lock_path: None,
            selection: Selection::default(),
            force: Force::None,
            shard: None,
            wait: false,
        }
    }
}

/// What the engine decided for one stage.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    UpToDate,
    /// Runs (or, for `status`, would run), and why.
    Run(String),
    /// Outside the selection (`--only`/`--from`/`--until`); its outputs are used as they are.
    NotSelected,
    /// Not part of this kind of run (a stage that does not shard, in a `--shard` run).
    Skipped(String),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub pipeline: String,
    pub stage: String,
    pub action: Action,
    /// Whether a pipeline name prefixes the stage in messages (sweeps).
    pub qualified: bool,
}

impl std::fmt::Display for Decision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.qualified {
            write!(f, "{}/", self.pipeline)?;
        }
        write!(f, "{}: ", self.stage)?;
        match &self.action {
            Action::UpToDate => write!(f, "up to date"),
            Action::Run(why) => write!(f, "{why}"),
            Action::NotSelected => write!(f, "not selected"),
            Action::Skipped(why) => write!(f, "skipped ({why})"),
        }
    }
}

/// What a run did.
#[derive(Debug, Default)]
pub struct RunReport {
    /// One per stage and pipeline, in the order they were decided.
    pub decisions: Vec<Decision>,
    /// The stages that ran, by pipeline name, in the order they were decided.
    pub summaries: Vec<(String, StageSummary)>,
    /// The stages that ran at the same time, wave by wave, as `pipeline/stage`.
    pub waves: Vec<Vec<String>>,
}

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Stage(#[from] StageError),
    #[error(transparent)]
    Lock(#[from] LockError),
    #[error(transparent)]
    RunLock(#[from] RunLockError),
    #[error(transparent)]
    Override(#[from] OverrideError),
    #[error("{option} {stage}: no such stage in {pipeline} (stages: {known})")]
    UnknownStage {
        option: &'static str,
        stage: String,
        pipeline: String,
        known: String,
    },
    #[error("{stage}: needs the outputs of {input}, which are missing; run {input} first (it is not selected)")]
    MissingInput { stage: String, input: String },
    #[error("merge: {0}")]
    Merge(String),
    #[error("publish: {0}; nothing was published")]
    Unpublishable(String),
    #[error("submit: {0}")]
    Submit(String),
    #[error(transparent)]
    Report(#[from] crate::report::ReportError),
    #[error("{0}")]
    Io(String),
}

/// The state of a stage's outputs once decided.
#[derive(Debug, Clone, PartialEq)]
enum Done {
    /// Present, with this digest.
    Digest(String),
    /// Will change (status only: the stage is stale).
    Stale,
    /// None to read.
    Missing,
}

/// One stage of one pipeline.
#[derive(Debug, Clone)]
struct Node {
    p: usize,
    name: String,
}

/// A stage that runs in this wave.
struct Job {
    node: Node,
    expected: Expected,
    forced: bool,
    /// Another variant makes (or made) this very stage: link its files instead.
    link: Option<Made>,
}

/// A stage made in this call, by stage name and key (sweeps link identical stages).
#[derive(Debug, Clone, PartialEq)]
enum Made {
    /// Finished, in this folder.
    Dir(PathBuf),
    /// Running in the current wave, as `pipeline/stage`.
    Pending(String),
}

/// Checks a selection against a pipeline and returns the selected stage names.
pub(crate) fn selected(
    pipeline: &Pipeline,
    sel: &Selection,
    force: &Force,
) -> Result<BTreeSet<String>, EngineError> {
    let names: BTreeSet<String> = pipeline.order.iter().cloned().collect();
    let check = |option: &'static str, s: &str| {
        if names.contains(s) {
            Ok(())
        } else {
            Err(EngineError::UnknownStage {
                option,
                stage: s.to_string(),
                pipeline: pipeline.config.name.clone(),
                known: pipeline.order.join(", "),
            })
        }
    };
    for s in &sel.only {
        check("--only", s)?;
    }
    if let Some(s) = &sel.from {
        check("--from", s)?;
    }
    if let Some(s) = &sel.until {
        check("--until", s)?;
    }
    if let Force::Stage(s) = force {
        check("--force", s)?;
    }
    let inputs = |n: &str| -> Vec<String> {
        pipeline
            .stage(n)
            .map(|s| s.inputs().to_vec())
            .unwrap_or_default()
    };
    let mut out = names.clone();
    if !sel.only.is_empty() {
        out = sel.only.iter().cloned().collect();
    }
    if let Some(from) = &sel.from {
        // `from` and everything downstream of it (order lists inputs first).
        let mut down: BTreeSet<String> = BTreeSet::from([from.clone()]);
        for n in &pipeline.order {
            if inputs(n).iter().any(|i| down.contains(i)) {
                down.insert(n.clone());
            }
        }
        out = out.intersection(&down).cloned().collect();
    }
    if let Some(until) = &sel.until {
        let mut up: BTreeSet<String> = BTreeSet::from([until.clone()]);
        for n in pipeline.order.iter().rev() {
            if up.contains(n) {
                up.extend(inputs(n));
            }
        }
        out = out.intersection(&up).cloned().collect();
    }
    Ok(out)
}

/// Runs `pipelines` (one pipeline, or a sweep's variants) as one graph.
pub fn run(pipelines: &[Pipeline], opts: &RunOptions) -> Result<RunReport, EngineError> {
    drive(pipelines, opts, false)
}

/// What [`run`] would do, without running or writing anything: each stage up to date or
/// stale with its reason (`fovea status`). Stages downstream of a stale stage are stale.
pub fn status(pipelines: &[Pipeline], opts: &RunOptions) -> Result<Vec<Decision>, EngineError> {
    drive(pipelines, opts, true).map(|r| r.decisions)
}

fn guards(pipelines: &[Pipeline], opts: &RunOptions) -> Vec<PathBuf> {
    let mut what: Vec<PathBuf> = pipelines
        .iter()
        .map(|p| {
            let d = store::Outputs::new(&opts.root, &p.config.name).datasets();
            match opts.shard {
                Some(s) => d.join(s.dir_name()),
                None => d,
            }
        })
        .collect();
    // One guard per pipeline beside the lock file (`.<x>.lock.yaml.<pipeline>.fovea-run.lock`):
    // two runs of one pipeline into different output folders exclude each other, while a
    // sweep's variants run apart (`--variant`, one job each) may run at once; their writes to
    // the shared lock file are serialised by `lock_file_writer`.
    if let (None, Some(lock)) = (opts.shard, &opts.lock_path) {
        for p in pipelines {
            what.push(beside(lock, &p.config.name));
        }
    }
    what
}

/// `<lock file>.<suffix>`, beside the lock file: the name a guard file is made from.
fn beside(lock: &Path, suffix: &str) -> PathBuf {
    let name = lock
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    lock.with_file_name(format!("{name}.{suffix}"))
}

/// The guard held while one run reads, changes and rewrites the lock file: runs of different
/// variants of one sweep share the file, so each write starts from what is on disk.
pub(crate) fn lock_file_writer(lock: &Path) -> Result<runlock::RunGuard, EngineError> {
    // `.` cannot be in a pipeline name, so no pipeline's run guard has this name.
    Ok(runlock::acquire(&[beside(lock, "writer.")], true)?)
}

/// Finishes or undoes folder swaps that a kill or power cut interrupted (`store::StageDir`),
/// before anything is decided: a folder rolled forward is then up to date by its manifest, and
/// no stale `.<stage>.old` blocks the next commit. Under the run lock.
fn recover_folders(pipelines: &[Pipeline], opts: &RunOptions) -> Result<(), EngineError> {
    for p in pipelines {
        let outputs = store::Outputs::new(&opts.root, &p.config.name);
        for name in &p.order {
            let Some(kind) = p.stage(name).map(|s| s.kind()) else {
                continue;
            };
            if opts.shard.is_some() && !kind.shards() {
                continue;
            }
            outputs
                .recover(name, kind, opts.shard)
                .map_err(StageError::from)?;
        }
    }
    Ok(())
}

fn drive(pipelines: &[Pipeline], opts: &RunOptions, dry: bool) -> Result<RunReport, EngineError> {
    let mut selected = Vec::new();
    for p in pipelines {
        selected.push(selected_for(p, opts)?);
    }
    let _guard = if dry {
        None
    } else {
        Some(runlock::acquire(&guards(pipelines, opts), opts.wait)?)
    };
    if !dry {
        recover_folders(pipelines, opts)?;
    }
    // A shard knows only its own folders; the lock file is `fovea merge`'s to write.
    let lock = match (&opts.lock_path, opts.shard) {
        (Some(path), None) => LockFile::read(path)?,
        _ => LockFile::default(),
    };
    let engine = Engine {
        pipelines,
        opts,
        cache: HashCache::open(&opts.root),
        lock: Mutex::new(lock),
        selected,
        dry,
        made: Mutex::new(BTreeMap::new()),
    };
    let threads = pipelines.first().map(|p| p.config.threads).unwrap_or(1);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| StageError::Threads {
            threads,
            message: e.to_string(),
        })?;
    let nodes: Vec<Node> = pipelines
        .iter()
        .enumerate()
        .flat_map(|(p, pl)| pl.order.iter().map(move |n| Node { p, name: n.clone() }))
        .collect();
    let mut done: BTreeMap<(usize, String), Done> = BTreeMap::new();
    let mut report = RunReport::default();
    let result = waves(&engine, &nodes, &mut done, &mut report, &pool);
    if !dry {
        engine.cache.save();
    }
    result.map(|()| report)
}

fn selected_for(p: &Pipeline, opts: &RunOptions) -> Result<BTreeSet<String>, EngineError> {
    selected(p, &opts.selection, &opts.force)
}

/// Runs every stage (no lock file, no caching: every stage runs), independent stages in
/// parallel on one pool of `threads` workers: what tests and benchmarks use. `fovea run` goes
/// through [`run`] instead, with the lock file, partial runs and sweeps.
pub fn run_pipeline(
    pipeline: &Pipeline,
    root: &Path,
    quiet: bool,
    force: bool,
) -> Result<Vec<StageSummary>, EngineError> {
    let opts = RunOptions {
        root: root.to_path_buf(),
        quiet,
        replace_foreign: force,
        ..RunOptions::default()
    };
    let report = run(std::slice::from_ref(pipeline), &opts)?;
    Ok(report.summaries.into_iter().map(|(_, s)| s).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn diamond() -> Pipeline {
        crate::pipeline::parse(
            "name: d
seed: 1
stages:
  sim: {kind: simulate, episodes: 3, steps_per_episode: 3, splits: {train: 0.34, val: 0.33, test: 0.33}}
  other: {kind: simulate, episodes: 3, steps_per_episode: 3, splits: {train: 0.34, val: 0.33, test: 0.33}}
  ren: {kind: render, inputs: [sim], resolution: 16}
  tr: {kind: train, inputs: [sim, ren], episodes: 1}
",
            "d.yaml",
        )
        .unwrap()
    }

    fn names(s: BTreeSet<String>) -> Vec<String> {
        s.into_iter().collect()
    }

    #[test]
    fn selections_follow_the_stage_graph() {
        let p = diamond();
        let sel = |only: &[&str], from: Option<&str>, until: Option<&str>| {
            let s = Selection {
                only: only.iter().map(|s| s.to_string()).collect(),
                from: from.map(str::to_string),
                until: until.map(str::to_string),
            };
            names(selected(&p, &s, &Force::None).unwrap())
        };
        assert_eq!(sel(&[], None, None), ["other", "ren", "sim", "tr"]);
        assert_eq!(sel(&["ren"], None, None), ["ren"]);
        assert_eq!(sel(&[], Some("ren"), None), ["ren", "tr"]);
        assert_eq!(sel(&[], Some("sim"), None), ["ren", "sim", "tr"]);
        assert_eq!(sel(&[], None, Some("ren")), ["ren", "sim"]);
        assert_eq!(sel(&[], Some("sim"), Some("ren")), ["ren", "sim"]);
        let bad = selected(&p, &Selection::default(), &Force::Stage("nope".into()));
        let msg = bad.unwrap_err().to_string();
        assert_eq!(
            msg,
            "--force nope: no such stage in d (stages: other, sim, ren, tr)"
        );
    }
}
