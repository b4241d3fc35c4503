//! Deciding each stage: up to date (its key matches the lock file or its folder's manifest, and
//! its files are unchanged), or why it must run; for `status`, without running anything.

use super::*;

/// Shared state of one engine call.
pub(super) struct Engine<'a> {
    pub(super) pipelines: &'a [Pipeline],
    pub(super) opts: &'a RunOptions,
    pub(super) cache: HashCache,
    pub(super) lock: Mutex<LockFile>,
    pub(super) selected: Vec<BTreeSet<String>>,
    pub(super) dry: bool,
    pub(super) made: Mutex<BTreeMap<(String, String), Made>>,
}

impl Engine<'_> {
    pub(super) fn qualified(&self) -> bool {
        self.pipelines.len() > 1
    }

    /// Where a stage's outputs would be (this shard's folder in a sharded run).
    pub(super) fn stage_dirs(&self, p: &Pipeline, stage: &str) -> Vec<PathBuf> {
        // A report stage writes the pipeline's whole `reports/<pipeline>/` folder.
        let Some(kind) = p.stage(stage).map(|s| s.kind()) else {
            return Vec::new();
        };
        let outputs = store::Outputs::new(&self.opts.root, &p.config.name);
        vec![outputs.of_kind(stage, kind, self.opts.shard)]
    }

    pub(super) fn rel(&self, dir: &Path) -> String {
        dir.strip_prefix(&self.opts.root)
            .unwrap_or(dir)
            .to_string_lossy()
            .into_owned()
    }

    /// The outputs a finished stage folder's manifest lists, if every file is there unchanged.
    pub(super) fn manifest_outputs(&self, dir: &Path) -> Option<(Manifest, OutputRecord)> {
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
        let outputs = OutputRecord {
            dir: self.rel(dir),
            files,
        };
        key::verify(&outputs, &self.opts.root, &self.cache).ok()?;
        Some((m, outputs))
    }

    /// Whether `--force` names this stage (or every stage).
    fn forced(&self, stage: &str) -> bool {
        match &self.opts.force {
            Force::All => true,
            Force::Stage(s) => s == stage,
            Force::None => false,
        }
    }

    /// Whether the stage's outputs are what `expected` asks for: Ok with the entry to record
    /// (and whether it was recovered from a manifest), or the reason it is stale. Without a
    /// lock file (outside a shard) nothing is cached: every stage runs.
    pub(super) fn current(
        &self,
        p: &Pipeline,
        stage: &str,
        expected: &Expected,
    ) -> Result<(LockEntry, bool), String> {
        if self.opts.lock_path.is_none() && self.opts.shard.is_none() {
            return Err("runs every stage (no lock file)".into());
        }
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
                // A shard is its slice: `shard=0` of 3 shards is not `shard=0` of 4.
                let slice = m.shard.as_ref().map(|s| (s.index, s.count));
                let wanted = self.opts.shard.map(|s| (s.index, s.count));
                if self.opts.shard.is_some() && slice != wanted {
                    let (k, n) = slice.unwrap_or((0, 1));
                    return Err(format!("made as shard {k}/{n}, not this run's slice"));
                }
                if m.key.as_deref() == Some(expected.key.as_str()) {
                    return Ok((expected.entry(outputs), true));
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
    pub(super) fn existing_digest(&self, p: &Pipeline, stage: &str) -> Done {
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
                let outputs = OutputRecord {
                    dir: self.rel(&dir),
                    files,
                };
                return Done::Digest(outputs.digest());
            }
        }
        Done::Missing
    }

    pub(super) fn record(
        &self,
        p: &Pipeline,
        stage: &str,
        entry: LockEntry,
    ) -> Result<(), EngineError> {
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
        // Another variant's run may have written the file since it was read: start from disk.
        let _writer = super::lock_file_writer(path)?;
        if path.exists() {
            let on_disk = LockFile::read(path)?;
            for (other, stages) in on_disk.pipelines {
                if other != p.config.name {
                    lock.pipelines.insert(other, stages);
                }
            }
        }
        lock.set(&p.config.name, stage, entry);
        // Stages no longer in the pipeline have nothing to compare against.
        if let Some(stages) = lock.pipelines.get_mut(&p.config.name) {
            stages.retain(|name, _| p.config.stages.contains_key(name));
        }
        lock.write(path)?;
        Ok(())
    }

    /// Records (and, verbose, prints) the decision for one stage.
    fn say(&self, p: &Pipeline, stage: &str, action: Action, report: &mut RunReport) {
        let d = Decision {
            pipeline: p.config.name.clone(),
            stage: stage.to_string(),
            action,
            qualified: self.qualified(),
        };
        if self.opts.verbose {
            println!("{d}");
        }
        report.decisions.push(d);
    }

    /// Decides one stage: Ok(None) when settled without running, Ok(Some(job)) to run it.
    pub(super) fn decide(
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
        let key_of = (node.p, name.clone());
        if self.opts.shard.is_some() && !stage.kind().shards() {
            let why = "does not shard: run it after fovea merge".into();
            self.say(p, name, Action::Skipped(why), report);
            done.insert(key_of, Done::Missing);
            return Ok(None);
        }
        let selected = self.selected[node.p].contains(name);
        let inputs = match self.inputs_of(node, stage.inputs(), selected, done)? {
            Inputs::Ready(inputs) => inputs,
            Inputs::Settled(action, state) => {
                self.say(p, name, action, report);
                done.insert(key_of, state);
                return Ok(None);
            }
        };
        if !selected {
            self.say(p, name, Action::NotSelected, report);
            done.insert(key_of, self.existing_digest(p, name));
            return Ok(None);
        }
        let expected = key::expected(p, name, inputs);
        let forced = self.forced(name);
        let why = match self.current(p, name, &expected) {
            Ok((entry, recovered)) if !forced => {
                self.say(p, name, Action::UpToDate, report);
                done.insert(key_of, Done::Digest(entry.outputs.digest()));
                if let Ok(mut made) = self.made.lock() {
                    made.entry((name.clone(), expected.key.clone()))
                        .or_insert_with(|| Made::Dir(self.opts.root.join(&entry.outputs.dir)));
                }
                if recovered {
                    self.record(p, name, entry)?;
                }
                return Ok(None);
            }
            Err(why) if !forced => why,
            _ => "forced".to_string(),
        };
        let linkable = !self.dry && !forced && self.opts.shard.is_none() && stage.kind().linkable();
        let (why, link) = if linkable {
            self.link_or_claim(p, name, &expected, why)
        } else {
            (why, None)
        };
        self.say(p, name, Action::Run(why), report);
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

    /// The digests of a stage's inputs, or how the stage is settled without them: stale after a
    /// stale input, not selected, or (status) without outputs to read. An input a selected stage
    /// needs that has no outputs is an error.
    fn inputs_of(
        &self,
        node: &Node,
        inputs: &[String],
        selected: bool,
        done: &BTreeMap<(usize, String), Done>,
    ) -> Result<Inputs, EngineError> {
        let mut digests = BTreeMap::new();
        for i in inputs {
            match done.get(&(node.p, i.clone())) {
                Some(Done::Digest(d)) => {
                    digests.insert(i.clone(), d.clone());
                }
                Some(Done::Stale) => {
                    let why = format!("input {i} is stale");
                    return Ok(Inputs::Settled(Action::Run(why), Done::Stale));
                }
                _ if !selected => return Ok(Inputs::Settled(Action::NotSelected, Done::Missing)),
                _ if self.dry => {
                    let why = format!("input {i} has no outputs");
                    return Ok(Inputs::Settled(Action::Run(why), Done::Stale));
                }
                _ => {
                    return Err(EngineError::MissingInput {
                        stage: node.name.clone(),
                        input: i.clone(),
                    })
                }
            }
        }
        Ok(Inputs::Ready(digests))
    }

    /// In a sweep, a stage identical (same name and key) to one made or being made in this
    /// call is linked to it (`why` says so); otherwise this stage claims the key, so that later
    /// identical stages link to it.
    fn link_or_claim(
        &self,
        p: &Pipeline,
        name: &str,
        expected: &Expected,
        why: String,
    ) -> (String, Option<Made>) {
        let Ok(mut made) = self.made.lock() else {
            return (why, None);
        };
        let key = (name.to_string(), expected.key.clone());
        if !made.contains_key(&key) {
            if let Some(dir) = self.recorded_elsewhere(p, name, &expected.key) {
                made.insert(key.clone(), Made::Dir(dir));
            }
        }
        match made.get(&key) {
            Some(m) => {
                let from = match m {
                    Made::Dir(d) => self.rel(d),
                    Made::Pending(l) => l.clone(),
                };
                (
                    format!("{why}; identical to {from}: linked"),
                    Some(m.clone()),
                )
            }
            None => {
                made.insert(key, Made::Pending(format!("{}/{name}", p.config.name)));
                (why, None)
            }
        }
    }
}

impl Engine<'_> {
    /// Another pipeline's stage of this name and key that the lock file records, its files
    /// still as recorded: made by an earlier run of another variant of the same sweep
    /// (`fovea run --variant`, one variant at a time), so that this one links it as a sweep
    /// run in one go would.
    fn recorded_elsewhere(&self, p: &Pipeline, name: &str, key: &str) -> Option<PathBuf> {
        let lock = self.lock.lock().ok()?;
        let (_, entry) = lock
            .pipelines
            .iter()
            .filter(|(other, _)| **other != p.config.name)
            .filter_map(|(other, stages)| Some((other, stages.get(name)?)))
            .find(|(_, e)| {
                e.key == key && key::verify(&e.outputs, &self.opts.root, &self.cache).is_ok()
            })?;
        Some(self.opts.root.join(&entry.outputs.dir))
    }
}

/// A stage's inputs as [`Engine::decide`] finds them.
enum Inputs {
    /// Every input has outputs, with these digests.
    Ready(BTreeMap<String, String>),
    /// The stage is settled without running: this decision, this state.
    Settled(Action, Done),
}
