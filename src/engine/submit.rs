//! `fovea submit --executor slurm`: a pipeline's out-of-date work as Slurm jobs, submitted and
//! left to run (the command returns with the job ids).
//!
//! The plan comes from the same content hashes as `fovea status`: a variant (a sweep's, or
//! the pipeline itself) whose every stage is up to date is not submitted. The first
//! out-of-date variant is one job (it makes the datasets the variants share); the others are
//! one job array after it (`--dependency=afterok`, at most `max_parallel` at once), each task
//! `fovea run --variant NAME`, which links the shared datasets the first recorded in the lock
//! file; a sweep ends with one job that runs the whole sweep (every stage up to date by then),
//! which writes the comparison table and the seeds aggregate. Every task gets the same `-S`
//! settings. What a job asks for is the pipeline's `resources:`, checked against the
//! partition's nodes and time limit (`sinfo`, `scontrol`) before anything is submitted: a
//! request no node can meet would pend for ever, so it is refused with the limits. Scripts go
//! to `<out>/sweeps/<pipeline>/submit/`, logs to `<out>/logs/slurm/`.

use super::{status, Action, EngineError, RunOptions};
use crate::pipeline::config::Resources;
use crate::pipeline::overrides::Variant;
use crate::pipeline::Pipeline;
use std::path::{Path, PathBuf};
use std::process::Command;

/// How to submit.
#[derive(Debug, Clone)]
pub struct SubmitOptions {
    /// The output root the jobs write (`--out`), absolute.
    pub root: PathBuf,
    /// The pipeline file, absolute, and its lock file.
    pub file: PathBuf,
    pub lock_path: PathBuf,
    /// The `-S` settings, as given, for every task.
    pub settings: Vec<String>,
    /// The fovea binary the jobs run (this one), absolute.
    pub fovea: PathBuf,
    pub partition: Option<String>,
    /// Array tasks running at once (`%K`).
    pub max_parallel: u32,
    /// Write the scripts and print the commands, submit nothing.
    pub dry_run: bool,
}

/// One submitted (or, dry, planned) job.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Job {
    /// What it runs, in words.
    pub what: String,
    /// The job id (`dry-run` when not submitted).
    pub id: String,
    pub script: PathBuf,
    /// The `sbatch` arguments, script last.
    pub args: Vec<String>,
}

/// A partition's largest node and its time limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    pub cpus: u64,
    pub memory_mb: u64,
    /// None: unlimited.
    pub time_min: Option<u64>,
}

/// Plans and submits `base`'s out-of-date `variants`; returns the jobs in submission order
/// (none when everything is up to date).
pub fn submit(
    base: &Pipeline,
    variants: &[Variant],
    opts: &SubmitOptions,
) -> Result<Vec<Job>, EngineError> {
    let pending = out_of_date(variants, opts)?;
    if pending.is_empty() {
        return Ok(Vec::new());
    }
    let res = base.config.resources.unwrap_or_default();
    let cpus = res.cpus.map_or(base.config.threads as u64, u64::from);
    if !opts.dry_run {
        check(&res, cpus, &limits(opts.partition.as_deref())?)?;
    }
    let scripts = opts
        .root
        .join("sweeps")
        .join(&base.config.name)
        .join("submit");
    let logs = opts.root.join("logs").join("slurm");
    for d in [&scripts, &logs] {
        std::fs::create_dir_all(d).map_err(|e| EngineError::Io(format!("{}: {e}", d.display())))?;
    }
    let request = Request {
        res,
        cpus,
        logs,
        partition: opts.partition.clone(),
    };
    let mut jobs = Vec::new();
    let mut waves: Vec<(&str, Vec<String>)> = vec![("first", vec![pending[0].clone()])];
    if pending.len() > 1 {
        waves.push(("rest", pending[1..].to_vec()));
    }
    for (wave, names) in waves {
        let script = scripts.join(format!("{wave}.sh"));
        write_script(&script, &array_script(opts, &names))?;
        let after = jobs.last().map(|j: &Job| j.id.clone());
        let job_name = format!("fovea-{}-{wave}", base.config.name);
        let args = request.args(
            &job_name,
            Some((names.len(), opts.max_parallel)),
            after,
            &script,
        );
        let what = format!("{} variant(s): {}", names.len(), names.join(", "));
        jobs.push(sbatch(what, script, args, opts.dry_run)?);
    }
    if !base.config.matrix.is_empty() {
        let script = scripts.join("sweep.sh");
        write_script(&script, &sweep_script(opts))?;
        let after = jobs.last().map(|j| j.id.clone());
        let job_name = format!("fovea-{}-sweep", base.config.name);
        let args = request.args(&job_name, None, after, &script);
        let what = "the whole sweep: its table and aggregate".to_string();
        jobs.push(sbatch(what, script, args, opts.dry_run)?);
    }
    Ok(jobs)
}

/// The variants with a stage `status` would run, in sweep order.
fn out_of_date(variants: &[Variant], opts: &SubmitOptions) -> Result<Vec<String>, EngineError> {
    let run = RunOptions {
        root: opts.root.clone(),
        lock_path: Some(opts.lock_path.clone()),
        quiet: true,
        ..RunOptions::default()
    };
    let pipelines: Vec<Pipeline> = variants.iter().map(|v| v.pipeline.clone()).collect();
    let stale: std::collections::BTreeSet<String> = status(&pipelines, &run)?
        .into_iter()
        .filter(|d| matches!(d.action, Action::Run(_)))
        .map(|d| d.pipeline)
        .collect();
    Ok(variants
        .iter()
        .filter(|v| stale.contains(&v.pipeline.config.name))
        .map(|v| v.name.clone())
        .collect())
}

/// What every job asks for.
struct Request {
    res: Resources,
    cpus: u64,
    logs: PathBuf,
    partition: Option<String>,
}

impl Request {
    /// `sbatch`'s arguments for one job: an array of `tasks` at most `cap` at once, after
    /// job `after`.
    fn args(
        &self,
        name: &str,
        array: Option<(usize, u32)>,
        after: Option<String>,
        script: &Path,
    ) -> Vec<String> {
        let mut a = vec![
            "--parsable".to_string(),
            format!("--job-name={name}"),
            format!("--cpus-per-task={}", self.cpus),
            format!("--mem={}M", self.res.memory_mb),
            format!("--time={}", self.res.time_min),
            // Preempted or requeued, a task starts again and resumes from its checkpoints; its
            // log keeps every start (progress lines every 5 s, and "resuming from ...").
            "--requeue".to_string(),
            "--open-mode=append".to_string(),
        ];
        match array {
            Some((tasks, cap)) => {
                a.push(format!("--output={}/%x-%A-%a.out", self.logs.display()));
                a.push(format!("--array=0-{}%{}", tasks - 1, cap.max(1)));
            }
            None => a.push(format!("--output={}/%x-%j.out", self.logs.display())),
        }
        if let Some(p) = &self.partition {
            a.push(format!("--partition={p}"));
        }
        if let Some(id) = after {
            // A failed earlier wave cancels this one rather than leaving it pending for ever
            // (DependencyNeverSatisfied), so a resubmission is the only copy.
            a.push(format!("--dependency=afterok:{id}"));
            a.push("--kill-on-invalid-dep=yes".to_string());
        }
        a.push(script.display().to_string());
        a
    }
}

/// `fovea run --variant` of the task's variant (`SLURM_ARRAY_TASK_ID` indexes `names`).
fn array_script(opts: &SubmitOptions, names: &[String]) -> String {
    let quoted: Vec<String> = names.iter().map(|n| quote(n)).collect();
    format!(
        "#!/bin/sh\n# Written by fovea submit: one task per variant.\nset -eu\nset -- {}\n\
         shift \"${{SLURM_ARRAY_TASK_ID:-0}}\"\nexec {} run {} --out {}{} --variant \"$1\"\n",
        quoted.join(" "),
        quote(&opts.fovea.display().to_string()),
        quote(&opts.file.display().to_string()),
        quote(&opts.root.display().to_string()),
        settings(opts)
    )
}

/// The whole sweep's run after its variants (their stages up to date): the table and the
/// seeds aggregate.
fn sweep_script(opts: &SubmitOptions) -> String {
    format!(
        "#!/bin/sh\n# Written by fovea submit: the sweep's table and aggregate.\nset -eu\n\
         exec {} run {} --out {}{}\n",
        quote(&opts.fovea.display().to_string()),
        quote(&opts.file.display().to_string()),
        quote(&opts.root.display().to_string()),
        settings(opts)
    )
}

fn settings(opts: &SubmitOptions) -> String {
    opts.settings
        .iter()
        .map(|s| format!(" -S {}", quote(s)))
        .collect()
}

/// `s` in single quotes for sh (a `'` inside as `'\''`).
fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}

fn write_script(path: &Path, text: &str) -> Result<(), EngineError> {
    crate::dataset::atomic::write_file(path, text.as_bytes())
        .map_err(|e| EngineError::Io(e.to_string()))
}

/// Runs `sbatch args` (or, dry, does not) and reads the job id it prints.
fn sbatch(what: String, script: PathBuf, args: Vec<String>, dry: bool) -> Result<Job, EngineError> {
    if dry {
        let id = "dry-run".to_string();
        return Ok(Job {
            what,
            id,
            script,
            args,
        });
    }
    // A dependency on a dry job cannot happen: a dry plan never reaches here.
    let out = Command::new("sbatch")
        .args(&args)
        .output()
        .map_err(|e| EngineError::Submit(format!("cannot run sbatch: {e}")))?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    let id = stdout.trim().split(';').next().unwrap_or("").to_string();
    if !out.status.success() || id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
        return Err(EngineError::Submit(format!(
            "sbatch {} failed ({}): {}{}",
            args.join(" "),
            out.status,
            stdout.trim(),
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    Ok(Job {
        what,
        id,
        script,
        args,
    })
}

/// The partition's (default: the cluster's default partition's) largest node and time limit.
pub fn limits(partition: Option<&str>) -> Result<Limits, EngineError> {
    let mut sinfo = Command::new("sinfo");
    sinfo.args(["-h", "-N", "-o", "%c %m %l"]);
    if let Some(p) = partition {
        sinfo.args(["-p", p]);
    }
    let out = sinfo
        .output()
        .map_err(|e| EngineError::Submit(format!("cannot run sinfo: {e}")))?;
    if !out.status.success() {
        return Err(EngineError::Submit(format!(
            "sinfo failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    parse_limits(&String::from_utf8_lossy(&out.stdout))
}

/// `sinfo -h -N -o "%c %m %l"`'s lines (CPUs, memory MB, time limit per node) as the largest
/// node's CPUs and memory and the longest time limit.
pub(crate) fn parse_limits(text: &str) -> Result<Limits, EngineError> {
    let mut best: Option<Limits> = None;
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let f: Vec<&str> = line.split_whitespace().collect();
        let (Some(c), Some(m), Some(t)) = (f.first(), f.get(1), f.get(2)) else {
            return Err(EngineError::Submit(format!("sinfo printed {line:?}")));
        };
        let num = |s: &str| s.trim_end_matches('+').parse::<u64>().ok();
        let (Some(cpus), Some(memory_mb)) = (num(c), num(m)) else {
            return Err(EngineError::Submit(format!("sinfo printed {line:?}")));
        };
        let time_min = slurm_minutes(t)?;
        let l = Limits {
            cpus,
            memory_mb,
            time_min,
        };
        best = Some(match best {
            None => l,
            Some(b) => Limits {
                cpus: b.cpus.max(l.cpus),
                memory_mb: b.memory_mb.max(l.memory_mb),
                time_min: b.time_min.zip(l.time_min).map(|(a, b)| a.max(b)),
            },
        });
    }
    best.ok_or_else(|| {
        EngineError::Submit("the partition has no nodes (sinfo printed none)".into())
    })
}

/// A Slurm time limit (`UNLIMITED`, `infinite`, `M`, `M:S`, `H:M:S`, `D-H`, `D-H:M`,
/// `D-H:M:S`) in whole minutes; None for unlimited.
pub(crate) fn slurm_minutes(t: &str) -> Result<Option<u64>, EngineError> {
    let bad = || EngineError::Submit(format!("cannot read the time limit {t:?}"));
    if t.eq_ignore_ascii_case("unlimited") || t.eq_ignore_ascii_case("infinite") {
        return Ok(None);
    }
    let (days, rest) = match t.split_once('-') {
        Some((d, r)) => (d.parse::<u64>().map_err(|_| bad())?, r),
        None => (0, t),
    };
    let parts: Vec<u64> = rest
        .split(':')
        .map(|p| p.parse::<u64>().map_err(|_| bad()))
        .collect::<Result<_, _>>()?;
    let with_days = t.contains('-');
    let minutes = match (with_days, parts.as_slice()) {
        (false, [m]) => *m,
        (false, [m, _s]) => *m,
        (_, [h, m, _s]) => h * 60 + m,
        (true, [h]) => h * 60,
        (true, [h, m]) => h * 60 + m,
        _ => return Err(bad()),
    };
    Ok(Some(days * 24 * 60 + minutes))
}

/// Refuses a request no node of the partition can meet (sbatch would accept it and the job
/// would pend for ever).
fn check(res: &Resources, cpus: u64, l: &Limits) -> Result<(), EngineError> {
    let mut over = Vec::new();
    if cpus > l.cpus {
        over.push(format!("{cpus} CPUs (the largest node has {})", l.cpus));
    }
    if res.memory_mb > l.memory_mb {
        over.push(format!(
            "{} MB (the largest node has {} MB)",
            res.memory_mb, l.memory_mb
        ));
    }
    if let Some(t) = l.time_min.filter(|t| res.time_min > *t) {
        over.push(format!(
            "{} minutes (the partition's limit is {t})",
            res.time_min
        ));
    }
    if over.is_empty() {
        return Ok(());
    }
    Err(EngineError::Submit(format!(
        "no node of the partition can run a job of {}: it would pend for ever; lower the \
         pipeline's resources: or choose another --partition",
        over.join(", ")
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slurm_time_limits_read_as_minutes() {
        assert_eq!(slurm_minutes("UNLIMITED").unwrap(), None);
        assert_eq!(slurm_minutes("60").unwrap(), Some(60));
        assert_eq!(slurm_minutes("1:00:00").unwrap(), Some(60));
        assert_eq!(slurm_minutes("2-00:30:00").unwrap(), Some(2 * 1440 + 30));
        assert_eq!(slurm_minutes("1-12").unwrap(), Some(1440 + 720));
        assert_eq!(slurm_minutes("30:15").unwrap(), Some(30));
        assert!(slurm_minutes("soon").is_err());
    }

    #[test]
    fn the_largest_node_sets_the_limits_and_a_request_over_them_is_refused() {
        let l = parse_limits("2 23081 1:00:00\n8 64000 1:00:00\n").unwrap();
        assert_eq!(
            l,
            Limits {
                cpus: 8,
                memory_mb: 64000,
                time_min: Some(60)
            }
        );
        let res = Resources {
            cpus: None,
            memory_mb: 128_000,
            time_min: 90,
        };
        let e = check(&res, 16, &l).unwrap_err().to_string();
        assert!(e.contains("16 CPUs (the largest node has 8)"), "{e}");
        assert!(e.contains("128000 MB"), "{e}");
        assert!(
            e.contains("90 minutes (the partition's limit is 60)"),
            "{e}"
        );
        assert!(
            check(&Resources::default(), 2, &l).is_err(),
            "120 min over 60"
        );
        let ok = Resources {
            time_min: 60,
            ..Resources::default()
        };
        assert!(check(&ok, 8, &l).is_ok());
        assert!(parse_limits("").is_err());
    }

    #[test]
    fn a_task_runs_its_variant_with_the_settings_quoted() {
        let opts = SubmitOptions {
            root: "/o ut".into(),
            file: "/p/s.yaml".into(),
            lock_path: "/p/s.lock.yaml".into(),
            settings: vec!["stages.a.b='x y'".into()],
            fovea: "/bin/fovea".into(),
            partition: None,
            max_parallel: 2,
            dry_run: true,
        };
        let s = array_script(&opts, &["s-a".into(), "s-b".into()]);
        assert!(s.starts_with("#!/bin/sh\n"), "{s}");
        assert!(s.contains("set -- 's-a' 's-b'\n"), "{s}");
        assert!(
            s.contains(
                "exec '/bin/fovea' run '/p/s.yaml' --out '/o ut' -S 'stages.a.b='\\''x y'\\''' --variant \"$1\""
            ),
            "{s}"
        );
    }
}
