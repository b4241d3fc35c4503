//! Running the decided stages: waves of ready stages at once on the shared pool, linking a
//! sweep's identical stages, and recording each made stage in the hash cache and lock file.

use super::plan::Engine;
use super::*;

impl Engine<'_> {
    /// Runs one stage on the current (pool) thread and records it.
    pub(super) fn execute(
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
        crate::memory::reset_peak_rss();
        let summary = crate::stage::run_stage(&ctx, name, stage)?;
        self.finish(job, summary)
    }

    /// Makes a stage by linking the files of the identical stage in `from` (hard links, or
    /// copies where the file system has none), through the same atomic stage folder.
    pub(super) fn link(
        &self,
        job: &Job,
        from: &Path,
    ) -> Result<(String, StageSummary, String), EngineError> {
        let p = &self.pipelines[job.node.p];
        let name = &job.node.name;
        let Some(kind) = p.stage(name).map(|s| s.kind()) else {
            return Err(EngineError::Io(format!("{name}: no such stage")));
        };
        let start = std::time::Instant::now();
        let source = Manifest::read(from).map_err(StageError::from)?;
        let rel = self.rel(from);
        let force = self.opts.replace_foreign || job.forced;
        let dir = store::Outputs::new(&self.opts.root, &p.config.name)
            .begin_of_kind(name, kind, force)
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
    pub(super) fn finish(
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
                None => store::hash_file(&summary.dir.join(file)).map_err(StageError::from)?,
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
        let outputs = OutputRecord {
            dir: self.rel(&summary.dir),
            files,
        };
        let digest = outputs.digest();
        self.record(p, name, job.expected.entry(outputs))?;
        Ok((p.config.name.clone(), summary, digest))
    }
}

/// What running (or linking) one job gave: its pipeline, summary and output digest.
type Outcome = Result<(String, StageSummary, String), EngineError>;

/// Decides every stage whose inputs are settled, runs those that need it together, and
/// repeats until every stage is settled.
pub(super) fn waves(
    engine: &Engine,
    nodes: &[Node],
    done: &mut BTreeMap<(usize, String), Done>,
    report: &mut RunReport,
    pool: &rayon::ThreadPool,
) -> Result<(), EngineError> {
    loop {
        let ready = ready(engine, nodes, done);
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
        let results = run_wave(engine, &jobs, pool);
        let mut first_error = None;
        for (job, r) in jobs.iter().zip(results) {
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

/// The stages not yet settled whose inputs all are.
fn ready<'n>(
    engine: &Engine,
    nodes: &'n [Node],
    done: &BTreeMap<(usize, String), Done>,
) -> Vec<&'n Node> {
    nodes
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
        .collect()
}

/// Runs one wave's jobs at the same time on `pool`, then links the stages identical to one
/// just made (or made before), in order. One outcome per job, in the jobs' order.
fn run_wave(engine: &Engine, jobs: &[Job], pool: &rayon::ThreadPool) -> Vec<Outcome> {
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
    for (job, slot) in jobs.iter().zip(&results) {
        if let Some(link) = &job.link {
            let r = link_job(engine, job, link);
            if let Ok(mut slot) = slot.lock() {
                *slot = Some(r);
            }
        }
    }
    jobs.iter()
        .zip(results)
        .map(|(job, slot)| {
            slot.into_inner().ok().flatten().unwrap_or_else(|| {
                Err(EngineError::Io(format!(
                    "{}: did not finish",
                    job.node.name
                )))
            })
        })
        .collect()
}

/// Links a job's stage to the identical one it names, once that one is made.
fn link_job(engine: &Engine, job: &Job, link: &Made) -> Outcome {
    let k = (job.node.name.clone(), job.expected.key.clone());
    let from = match link {
        Made::Dir(d) => Some(d.clone()),
        Made::Pending(_) => match engine.made.lock().ok().and_then(|m| m.get(&k).cloned()) {
            Some(Made::Dir(d)) => Some(d),
            _ => None,
        },
    };
    match from {
        Some(d) => engine.link(job, &d),
        None => Err(EngineError::Io(format!(
            "{}: the identical stage it links to failed",
            job.node.name
        ))),
    }
}
