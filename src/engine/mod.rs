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
//! - **Shards** ([`shard`], [`merge`]): `--shard K/N` makes a slice of the dataset stages.
//! - **Safety** ([`runlock`]): one run per pipeline at a time. Outputs are swapped in whole
//!   (`stage::output`), the lock file is rewritten atomically after each stage, and a stage
//!   folder whose manifest carries the expected key counts as finished even if a kill came
//!   before the lock file was updated; so a killed run is resumed by running again.

pub mod hash;
pub mod key;
pub mod lock;
pub mod memory;
pub mod merge;
pub mod runlock;
pub mod shard;
pub mod table;

use crate::pipeline::overrides::OverrideError;
use crate::pipeline::Pipeline;
use crate::stage::output::Manifest;
use crate::stage::{StageContext, StageError, StageSummary};
use hash::HashCache;
use key::Expected;
use lock::{FileRecord, LockEntry, LockError, LockFile, Outputs};
use runlock::RunLockError;
use shard::Shard;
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
pub fn selected(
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

/// Shared state of one engine call.
struct Engine<'a> {
    pipelines: &'a [Pipeline],
    opts: &'a RunOptions,
    cache: HashCache,
    lock: Mutex<LockFile>,
    selected: Vec<BTreeSet<String>>,
    dry: bool,
    made: Mutex<BTreeMap<(String, String), Made>>,
}

impl Engine<'_> {
    fn qualified(&self) -> bool {
        self.pipelines.len() > 1
    }

    /// Where a stage's outputs would be (this shard's folder in a sharded run).
    fn stage_dirs(&self, p: &Pipeline, stage: &str) -> Vec<PathBuf> {
        let root = &self.opts.root;
        let name = &p.config.name;
        let data = root.join("datasets").join(name).join(stage);
        match self.opts.shard {
            Some(s) => vec![data.join(s.dir_name())],
            None => vec![data, root.join("reports").join(name).join(stage)],
        }
    }

    fn rel(&self, dir: &Path) -> String {
        dir.strip_prefix(&self.opts.root)
            .unwrap_or(dir)
            .to_string_lossy()
            .into_owned()
    }

    /// The outputs a finished stage folder's manifest lists, if every file is there unchanged.
    fn manifest_outputs(&self, dir: &Path) -> Option<(Manifest, Outputs)> {
        let m = Manifest::read(dir).ok()?;
        let mut files = BTreeMap::new();
        for (name, bytes) in &m.files {
            let blake3 = m.hashes.get(name)?.clone();
            files.insert(
                name.clone(),
                FileRecord {
                    bytes: *bytes,
                    blake3,
                },
            );
        }
        let outputs = Outputs {
            dir: self.rel(dir),
            files,
        };
        key::verify(&outputs, &self.opts.root, &self.cache).ok()?;
        Some((m, outputs))
    }

    fn entry(&self, expected: &Expected, outputs: Outputs) -> LockEntry {
        LockEntry {
            kind: expected.kind.clone(),
            key: expected.key.clone(),
            seed: expected.seed,
            fovea_version: expected.fovea_version.clone(),
            params: expected.params.clone(),
            inputs: expected.inputs.clone(),
            outputs,
        }
    }

    /// Whether the stage's outputs are what `expected` asks for: Ok with the entry to record
    /// (and whether it was recovered from a manifest), or the reason it is stale.
    fn current(
        &self,
        p: &Pipeline,
        stage: &str,
        expected: &Expected,
    ) -> Result<(LockEntry, bool), String> {
        let recorded = if self.opts.shard.is_some() {
            None
        } else {
            self.lock
                .lock()
                .ok()
                .and_then(|l| l.entry(&p.config.name, stage).cloned())
        };
        let reason = match &recorded {
            Some(e) => match key::key_change(e, expected, stage) {
                None => match key::verify(&e.outputs, &self.opts.root, &self.cache) {
                    Ok(()) => return Ok((e.clone(), false)),
                    Err(why) => why,
                },
                Some(why) => why,
            },
            None => String::new(),
        };
        // A folder finished with the expected key (a run killed before it updated the lock
        // file, a shard, a merge) is as good as a lock entry.
        let dirs = self.stage_dirs(p, stage);
        for dir in &dirs {
            if let Some((m, outputs)) = self.manifest_outputs(dir) {
                if m.key.as_deref() == Some(expected.key.as_str()) {
                    return Ok((self.entry(expected, outputs), true));
                }
            }
        }
        if !reason.is_empty() {
            return Err(reason);
        }
        let manifests: Vec<Manifest> = dirs.iter().filter_map(|d| Manifest::read(d).ok()).collect();
        if manifests.iter().any(|m| m.key.is_some()) {
            Err("made from other settings or inputs than these".into())
        } else if !manifests.is_empty() || dirs.iter().any(|d| d.exists()) {
            Err("not in the lock file".into())
        } else {
            Err("not run before".into())
        }
    }

    /// Outputs a stage outside the selection has, whether current or not.
    fn existing_digest(&self, p: &Pipeline, stage: &str) -> Done {
        if self.opts.shard.is_none() {
            let recorded = self
                .lock
                .lock()
                .ok()
                .and_then(|l| l.entry(&p.config.name, stage).cloned());
            if let Some(e) = recorded {
                if key::verify(&e.outputs, &self.opts.root, &self.cache).is_ok() {
                    return Done::Digest(e.outputs.digest());
                }
            }
        }
        for dir in self.stage_dirs(p, stage) {
            if let Some((_, outputs)) = self.manifest_outputs(&dir) {
                return Done::Digest(outputs.digest());
            }
            // Changed since it was made: its files as they are now.
            if let Ok(m) = Manifest::read(&dir) {
                let mut files = BTreeMap::new();
                for (name, _) in &m.files {
                    match self.cache.hash(&dir.join(name)) {
                        Some((bytes, blake3)) => {
                            files.insert(name.clone(), FileRecord { bytes, blake3 });
                        }
                        None => return Done::Missing,
                    }
                }
                let outputs = Outputs {
                    dir: self.rel(&dir),
                    files,
                };
                return Done::Digest(outputs.digest());
            }
        }
        Done::Missing
    }

    fn record(&self, p: &Pipeline, stage: &str, entry: LockEntry) -> Result<(), EngineError> {
        if self.dry || self.opts.shard.is_some() {
            return Ok(());
        }
        let Some(path) = &self.opts.lock_path else {
            return Ok(());
        };
        let mut lock = self
            .lock
            .lock()
            .map_err(|_| EngineError::Io("lock file state poisoned".into()))?;
        lock.set(&p.config.name, stage, entry);
        // Stages no longer in the pipeline have nothing to compare against.
        if let Some(stages) = lock.pipelines.get_mut(&p.config.name) {
            stages.retain(|name, _| p.config.stages.contains_key(name));
        }
        lock.write(path)?;
        Ok(())
    }

    /// Decides one stage: Ok(None) when settled without running, Ok(Some(job)) to run it.
    fn decide(
        &self,
        node: &Node,
        done: &mut BTreeMap<(usize, String), Done>,
        report: &mut RunReport,
    ) -> Result<Option<Job>, EngineError> {
        let p = &self.pipelines[node.p];
        let name = &node.name;
        let Some(stage) = p.stage(name) else {
            return Ok(None);
        };
        let mut say = |action: Action| {
            let d = Decision {
                pipeline: p.config.name.clone(),
                stage: name.clone(),
                action,
                qualified: self.qualified(),
            };
            if self.opts.verbose {
                println!("{d}");
            }
            report.decisions.push(d);
        };
        let key_of = (node.p, name.clone());
        if self.opts.shard.is_some() && !shard::shards_kind(stage.kind()) {
            say(Action::Skipped(
                "does not shard: run it after fovea merge".into(),
            ));
            done.insert(key_of, Done::Missing);
            return Ok(None);
        }
        let selected = self.selected[node.p].contains(name);
        let mut inputs = BTreeMap::new();
        for i in stage.inputs() {
            match done.get(&(node.p, i.clone())) {
                Some(Done::Digest(d)) => {
                    inputs.insert(i.clone(), d.clone());
                }
                Some(Done::Stale) => {
                    say(Action::Run(format!("input {i} is stale")));
                    done.insert(key_of, Done::Stale);
                    return Ok(None);
                }
                _ if !selected => {
                    say(Action::NotSelected);
                    done.insert(key_of, Done::Missing);
                    return Ok(None);
                }
                _ if self.dry => {
                    say(Action::Run(format!("input {i} has no outputs")));
                    done.insert(key_of, Done::Stale);
                    return Ok(None);
                }
                _ => {
                    return Err(EngineError::MissingInput {
                        stage: name.clone(),
                        input: i.clone(),
                    })
                }
            }
        }
        if !selected {
            say(Action::NotSelected);
            done.insert(key_of, self.existing_digest(p, name));
            return Ok(None);
        }
        let expected = key::expected(p, name, inputs);
        let forced = match &self.opts.force {
            Force::All => true,
            Force::Stage(s) => s == name,
            Force::None => false,
        };
        let current = if self.opts.lock_path.is_some() || self.opts.shard.is_some() {
            self.current(p, name, &expected)
        } else {
            Err("runs every stage (no lock file)".into())
        };
        match current {
            Ok((entry, recovered)) if !forced => {
                say(Action::UpToDate);
                done.insert(key_of, Done::Digest(entry.outputs.digest()));
                if let Ok(mut made) = self.made.lock() {
                    made.entry((name.clone(), expected.key.clone()))
                        .or_insert_with(|| Made::Dir(self.opts.root.join(&entry.outputs.dir)));
                }
                if recovered {
                    self.record(p, name, entry)?;
                }
                Ok(None)
            }
            other => {
                let mut why = match other {
                    _ if forced => "forced".to_string(),
                    Err(why) => why,
                    Ok(_) => "forced".to_string(),
                };
                let mut link = None;
                if !self.dry && !forced && self.opts.shard.is_none() {
                    if let Ok(mut made) = self.made.lock() {
                        let label = format!("{}/{name}", p.config.name);
                        match made.get(&(name.clone(), expected.key.clone())) {
                            Some(m) => {
                                let from = match m {
                                    Made::Dir(d) => self.rel(d),
                                    Made::Pending(l) => l.clone(),
                                };
                                why = format!("{why}; identical to {from}: linked");
                                link = Some(m.clone());
                            }
                            None => {
                                made.insert(
                                    (name.clone(), expected.key.clone()),
                                    Made::Pending(label),
                                );
                            }
                        }
                    }
                }
                say(Action::Run(why));
                if self.dry {
                    done.insert(key_of, Done::Stale);
                    return Ok(None);
                }
                Ok(Some(Job {
                    node: node.clone(),
                    expected,
                    forced,
                    link,
                }))
            }
        }
    }

    /// Runs one stage on the current (pool) thread and records it.
    fn execute(
        &self,
        job: &Job,
        pool: &rayon::ThreadPool,
    ) -> Result<(String, StageSummary, String), EngineError> {
        let p = &self.pipelines[job.node.p];
        let name = &job.node.name;
        let stage = p
            .stage(name)
            .ok_or_else(|| EngineError::Io(format!("{name}: no such stage")))?;
        let ctx = StageContext {
            pipeline: p,
            root: self.opts.root.clone(),
            quiet: self.opts.quiet,
            force: self.opts.replace_foreign || job.forced,
            pool,
            key: Some(job.expected.key.clone()),
            shard: self.opts.shard,
        };
        memory::reset_peak_rss();
        let summary = crate::stage::run_stage(&ctx, name, stage)?;
        self.finish(job, summary)
    }

    /// Makes a stage by linking the files of the identical stage in `from` (hard links, or
    /// copies where the file system has none), through the same atomic stage folder.
    fn link(&self, job: &Job, from: &Path) -> Result<(String, StageSummary, String), EngineError> {
        let p = &self.pipelines[job.node.p];
        let name = &job.node.name;
        let kind = p.stage(name).map(|s| s.kind()).unwrap_or("");
        let start = std::time::Instant::now();
        let source = Manifest::read(from).map_err(StageError::from)?;
        let rel = self.rel(from);
        let area = if rel.starts_with("reports") {
            "reports"
        } else {
            "datasets"
        };
        let force = self.opts.replace_foreign || job.forced;
        let dir = crate::stage::output::StageDir::begin(
            &self.opts.root,
            area,
            &p.config.name,
            name,
            force,
        )
        .map_err(StageError::from)?;
        for (file, _) in &source.files {
            let to = dir.file(file).map_err(StageError::from)?;
            let src = from.join(file);
            if std::fs::hard_link(&src, &to).is_err() {
                std::fs::copy(&src, &to)
                    .map_err(|e| EngineError::Io(format!("{}: {e}", src.display())))?;
            }
        }
        let manifest = Manifest {
            pipeline: p.config.name.clone(),
            stage: name.clone(),
            key: Some(job.expected.key.clone()),
            linked_from: Some(rel),
            ..source.clone()
        };
        let out = dir.commit(manifest).map_err(StageError::from)?;
        let summary = StageSummary {
            stage: name.clone(),
            kind,
            dir: out,
            rows: source.rows,
            wall_s: start.elapsed().as_secs_f64(),
        };
        self.finish(job, summary)
    }

    /// Records a made stage: its files' hashes in the cache, its entry in the lock file.
    fn finish(
        &self,
        job: &Job,
        summary: StageSummary,
    ) -> Result<(String, StageSummary, String), EngineError> {
        let p = &self.pipelines[job.node.p];
        let name = &job.node.name;
        let m = Manifest::read(&summary.dir).map_err(StageError::from)?;
        let mut files = BTreeMap::new();
        for (file, bytes) in &m.files {
            let blake3 = match m.hashes.get(file) {
                Some(h) => h.clone(),
                None => crate::stage::output::hash_file(&summary.dir.join(file))
                    .map_err(StageError::from)?,
            };
            self.cache.remember(&summary.dir.join(file), &blake3);
            files.insert(
                file.clone(),
                FileRecord {
                    bytes: *bytes,
                    blake3,
                },
            );
        }
        let outputs = Outputs {
            dir: self.rel(&summary.dir),
            files,
        };
        let digest = outputs.digest();
        self.record(p, name, self.entry(&job.expected, outputs))?;
        Ok((p.config.name.clone(), summary, digest))
    }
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
            let d = opts.root.join("datasets").join(&p.config.name);
            match opts.shard {
                Some(s) => d.join(s.dir_name()),
                None => d,
            }
        })
        .collect();
    if opts.shard.is_none() {
        what.extend(opts.lock_path.clone());
    }
    what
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

/// Decides every stage whose inputs are settled, runs those that need it together, and
/// repeats until every stage is settled.
fn waves(
    engine: &Engine,
    nodes: &[Node],
    done: &mut BTreeMap<(usize, String), Done>,
    report: &mut RunReport,
    pool: &rayon::ThreadPool,
) -> Result<(), EngineError> {
    loop {
        let ready: Vec<&Node> = nodes
            .iter()
            .filter(|n| !done.contains_key(&(n.p, n.name.clone())))
            .filter(|n| {
                engine.pipelines[n.p]
                    .stage(&n.name)
                    .map(|s| {
                        s.inputs()
                            .iter()
                            .all(|i| done.contains_key(&(n.p, i.clone())))
                    })
                    .unwrap_or(true)
            })
            .collect();
        if ready.is_empty() {
            return Ok(());
        }
        let mut jobs = Vec::new();
        for n in ready {
            match engine.decide(n, done, report)? {
                Some(job) => jobs.push(job),
                None => {
                    done.entry((n.p, n.name.clone())).or_insert(Done::Missing);
                }
            }
        }
        if jobs.is_empty() {
            continue;
        }
        report.waves.push(
            jobs.iter()
                .map(|j| format!("{}/{}", engine.pipelines[j.node.p].config.name, j.node.name))
                .collect(),
        );
        type Outcome = Result<(String, StageSummary, String), EngineError>;
        let results: Vec<Mutex<Option<Outcome>>> = jobs.iter().map(|_| Mutex::new(None)).collect();
        pool.scope(|s| {
            for (job, slot) in jobs.iter().zip(&results) {
                if job.link.is_some() {
                    continue;
                }
                s.spawn(move |_| {
                    let r = engine.execute(job, pool);
                    if let Ok(mut made) = engine.made.lock() {
                        let k = (job.node.name.clone(), job.expected.key.clone());
                        match &r {
                            Ok((_, summary, _)) => made.insert(k, Made::Dir(summary.dir.clone())),
                            Err(_) => made.remove(&k),
                        };
                    }
                    if let Ok(mut slot) = slot.lock() {
                        *slot = Some(r);
                    }
                });
            }
        });
        // Then the stages identical to one just made (or made before): linked, in order.
        for (job, slot) in jobs.iter().zip(&results) {
            let Some(link) = &job.link else { continue };
            let k = (job.node.name.clone(), job.expected.key.clone());
            let from = match link {
                Made::Dir(d) => Some(d.clone()),
                Made::Pending(_) => {
                    match engine.made.lock().ok().and_then(|m| m.get(&k).cloned()) {
                        Some(Made::Dir(d)) => Some(d),
                        _ => None,
                    }
                }
            };
            let r = match from {
                Some(d) => engine.link(job, &d),
                None => Err(EngineError::Io(format!(
                    "{}: the identical stage it links to failed",
                    job.node.name
                ))),
            };
            if let Ok(mut slot) = slot.lock() {
                *slot = Some(r);
            }
        }
        let mut first_error = None;
        for (job, slot) in jobs.iter().zip(results) {
            let r = slot.into_inner().ok().flatten().unwrap_or_else(|| {
                Err(EngineError::Io(format!(
                    "{}: did not finish",
                    job.node.name
                )))
            });
            match r {
                Ok((pipeline, summary, digest)) => {
                    done.insert((job.node.p, job.node.name.clone()), Done::Digest(digest));
                    report.summaries.push((pipeline, summary));
                }
                Err(e) => {
                    done.insert((job.node.p, job.node.name.clone()), Done::Missing);
                    first_error.get_or_insert(e);
                }
            }
        }
        if let Some(e) = first_error {
            return Err(e);
        }
    }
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
