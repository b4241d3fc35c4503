//! `fovea submit` on a real one-node Slurm cluster, started here from Debian's packages
//! (slurmctld, slurmd, munge; `scripts/test-deps` installs them when run as root): a two-seed
//! sweep submitted with one command ends with the same models and metrics, byte for byte, as a
//! local `fovea run`; the second variant links the first's datasets; resubmitting finds
//! nothing to do; a request no node can meet is refused before anything is submitted; a
//! training task requeued after its first checkpoint resumes from it to the same model; a
//! failed first wave cancels the later ones and a resubmission finishes the work. The
//! daemons this test starts are stopped by the pids they wrote, never by name. Without root or
//! without the packages the test says why and is skipped, as the browser test is.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Ports away from a real cluster's defaults (6817, 6818).
const PORTS: (u16, u16) = (16817, 16818);

/// The cluster's daemons; stopped on drop (munged only if this test started it).
struct Cluster {
    conf: PathBuf,
    pid_files: Vec<PathBuf>,
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for f in &self.pid_files {
            if let Ok(pid) = std::fs::read_to_string(f) {
                let _ = Command::new("kill").arg(pid.trim()).status();
            }
        }
    }
}

fn slurm_conf(dir: &Path) -> String {
    let mem_mb = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|m| {
            let kb = m
                .lines()
                .next()?
                .split_whitespace()
                .nth(1)?
                .parse::<u64>()
                .ok()?;
            Some(kb / 1024 - 1024)
        })
        .unwrap_or(2048);
    let d = dir.display();
    format!(
        "ClusterName=foveatest\nSlurmctldHost=localhost(127.0.0.1)\nSlurmUser=root\n\
         SlurmdUser=root\nSlurmctldPort={}\nSlurmdPort={}\nStateSaveLocation={d}/state\n\
         SlurmdSpoolDir={d}/spool\nSlurmctldPidFile={d}/slurmctld.pid\n\
         SlurmdPidFile={d}/slurmd.pid\nSlurmctldLogFile={d}/slurmctld.log\n\
         SlurmdLogFile={d}/slurmd.log\nProctrackType=proctrack/linuxproc\nTaskPlugin=task/none\n\
         JobAcctGatherType=jobacct_gather/none\nAccountingStorageType=accounting_storage/none\n\
         SchedulerType=sched/backfill\nSelectType=select/cons_tres\n\
         SelectTypeParameters=CR_Core_Memory\nReturnToService=2\nMpiDefault=none\n\
         AuthType=auth/munge\nDefMemPerCPU=512\n\
         NodeName=localhost NodeAddr=127.0.0.1 CPUs=2 RealMemory={mem_mb} State=UNKNOWN\n\
         PartitionName=debug Nodes=localhost Default=YES MaxTime=60 State=UP\n",
        PORTS.0, PORTS.1
    )
}

/// Why this machine cannot start a cluster, if it cannot.
fn cannot_start() -> Option<String> {
    let uid = Command::new("id").arg("-u").output().ok()?;
    if String::from_utf8_lossy(&uid.stdout).trim() != "0" {
        return Some("not root (slurmd and munged need it)".into());
    }
    for bin in ["slurmctld", "slurmd", "sbatch", "munged"] {
        let found = Command::new("sh")
            .args(["-c", &format!("command -v {bin}")])
            .output()
            .is_ok_and(|o| o.status.success());
        if !found {
            return Some(format!(
                "{bin} is not installed (scripts/test-deps installs it as root)"
            ));
        }
    }
    None
}

fn start(dir: &Path) -> Cluster {
    for sub in ["state", "spool"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    let conf = dir.join("slurm.conf");
    std::fs::write(&conf, slurm_conf(dir)).unwrap();
    let mut pid_files = Vec::new();
    if !Path::new("/run/munge/munge.socket.2").exists() {
        std::fs::create_dir_all("/run/munge").unwrap();
        Command::new("chown")
            .args(["munge:munge", "/run/munge"])
            .status()
            .unwrap();
        let s = Command::new("runuser")
            .args(["-u", "munge", "--", "munged"])
            .status()
            .unwrap();
        assert!(s.success(), "munged did not start");
        pid_files.push(PathBuf::from("/run/munge/munged.pid"));
    }
    let c = conf.to_str().unwrap();
    let s = Command::new("slurmctld").args(["-f", c]).status().unwrap();
    assert!(s.success(), "slurmctld did not start");
    pid_files.insert(0, dir.join("slurmctld.pid"));
    let s = Command::new("slurmd")
        .args(["-f", c, "-N", "localhost"])
        .status()
        .unwrap();
    assert!(s.success(), "slurmd did not start");
    pid_files.insert(0, dir.join("slurmd.pid"));
    let cluster = Cluster { conf, pid_files };
    let deadline = Instant::now() + Duration::from_secs(20);
    while sinfo_state(&cluster) != "idle" {
        assert!(
            Instant::now() < deadline,
            "the node never became idle: {}",
            sinfo_state(&cluster)
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    cluster
}

fn sinfo_state(c: &Cluster) -> String {
    let o = Command::new("sinfo")
        .env("SLURM_CONF", &c.conf)
        .args(["-h", "-o", "%T"])
        .output()
        .unwrap();
    String::from_utf8_lossy(&o.stdout).trim().to_string()
}

fn fovea(c: Option<&Cluster>, args: &[&str], file: &Path, out: &Path) -> (bool, String, String) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_fovea"));
    if let Some(c) = c {
        cmd.env("SLURM_CONF", &c.conf);
    }
    let o = cmd
        .arg("--quiet")
        .args(&args[..1])
        .arg(file)
        .arg("--out")
        .arg(out)
        .args(&args[1..])
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn a_seeds_sweep_submitted_to_slurm_equals_the_local_run() {
    if let Some(why) = cannot_start() {
        eprintln!("skipping the Slurm test: {why}");
        return;
    }
    let dir = common::scratch("slurm");
    let cluster = start(&dir.join("cluster"));
    let text = common::tiny(
        "evtiny",
        &[
            "name=sub",
            "matrix={training_seed: [4, 5]}",
            "resources={memory_mb: 1000, time_min: 10}",
        ],
    );
    let (local, remote) = (dir.join("local"), dir.join("remote"));
    for d in [&local, &remote] {
        std::fs::create_dir_all(d).unwrap();
        std::fs::write(d.join("sub.yaml"), &text).unwrap();
    }
    let (ok, _, err) = fovea(None, &["run"], &local.join("sub.yaml"), &local.join("out"));
    assert!(ok, "{err}");

    let (file, out) = (remote.join("sub.yaml"), remote.join("out"));
    let submitted = Instant::now();
    let (ok, stdout, err) = fovea(Some(&cluster), &["submit"], &file, &out);
    assert!(ok, "{err}");
    assert_eq!(stdout.matches("submitted job ").count(), 3, "{stdout}");
    wait_for_empty_queue(&cluster, submitted + Duration::from_secs(180));
    eprintln!(
        "the sweep's 3 jobs ran in {:.1} s",
        submitted.elapsed().as_secs_f64()
    );
    for v in ["sub-training_seed_4", "sub-training_seed_5"] {
        for f in [
            "dqn/model.safetensors",
            "tab/q_table.json",
            "evaluate/metrics.json",
        ] {
            let read = |root: &Path| std::fs::read(root.join(format!("out/datasets/{v}/{f}")));
            assert_eq!(read(&local).unwrap(), read(&remote).unwrap(), "{v}/{f}");
        }
    }
    // The second wave's log, under the output root: it linked the first's datasets.
    let rest = std::fs::read_dir(out.join("logs/slurm"))
        .unwrap()
        .flatten()
        .find(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with("fovea-sub-rest-")
        })
        .expect("a log of the second wave");
    let logs = std::fs::read_to_string(rest.path()).unwrap();
    assert!(
        logs.contains("identical to datasets/sub-training_seed_4/simulate: linked"),
        "{logs}"
    );
    assert!(out.join("sweeps/sub/seeds/seeds.json").is_file());
    assert!(out.join("sweeps/sub/matrix.csv").is_file());

    let (_, status, _) = fovea(None, &["status"], &file, &out);
    let (ok, stdout, err) = fovea(Some(&cluster), &["submit"], &file, &out);
    assert!(
        ok && stdout.contains("nothing to submit"),
        "{status}\n{stdout}{err}"
    );
    let (ok, stdout, err) = fovea(
        Some(&cluster),
        &[
            "submit",
            "-S",
            "resources.memory_mb=10000000",
            "-S",
            "stages.dqn.episodes=5",
        ],
        &file,
        &out,
    );
    assert!(!ok, "{stdout}");
    assert!(
        err.contains("no node of the partition can run a job of 10000000 MB"),
        "{err}"
    );
    let q = Command::new("squeue")
        .env("SLURM_CONF", &cluster.conf)
        .arg("-h")
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&q.stdout).trim().is_empty(),
        "nothing was submitted"
    );
    a_requeued_training_task_resumes_to_the_same_model(&cluster, &dir);
    a_failed_wave_cancels_the_next_and_a_resubmission_finishes(&cluster, &dir);
    drop(cluster);
}

/// A first wave that fails (here made to abort while committing its first stage) cancels the
/// waves that depend on it instead of leaving them pending for ever, and `fovea submit` again
/// submits the work that is still not done, which then finishes.
fn a_failed_wave_cancels_the_next_and_a_resubmission_finishes(c: &Cluster, dir: &Path) {
    let text = common::tiny(
        "evtiny",
        &[
            "name=fail",
            "matrix={training_seed: [4, 5]}",
            "resources={memory_mb: 1000, time_min: 10}",
        ],
    );
    let remote = dir.join("fail");
    std::fs::create_dir_all(&remote).unwrap();
    let (file, out) = (remote.join("fail.yaml"), remote.join("out"));
    std::fs::write(&file, &text).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .env("SLURM_CONF", &c.conf)
        .env(fovea::store::FAULT_ABORT_IN_SWAP, "manifest")
        .arg("submit")
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    wait_for_empty_queue(c, Instant::now() + Duration::from_secs(60));
    assert!(
        !out.join("sweeps/fail/seeds").exists(),
        "the later waves did not run"
    );
    let (ok, stdout, err) = fovea(Some(c), &["submit"], &file, &out);
    assert!(ok, "{err}");
    assert_eq!(stdout.matches("submitted job ").count(), 3, "{stdout}");
    wait_for_empty_queue(c, Instant::now() + Duration::from_secs(120));
    assert!(out.join("sweeps/fail/seeds/seeds.json").is_file());
    let (ok, stdout, _) = fovea(Some(c), &["submit"], &file, &out);
    assert!(ok && stdout.contains("nothing to submit"), "{stdout}");
}

fn queue(c: &Cluster) -> String {
    let q = Command::new("squeue")
        .env("SLURM_CONF", &c.conf)
        .arg("-h")
        .output()
        .unwrap();
    String::from_utf8_lossy(&q.stdout).trim().to_string()
}

fn wait_for_empty_queue(c: &Cluster, deadline: Instant) {
    loop {
        let q = queue(c);
        if q.is_empty() {
            return;
        }
        assert!(Instant::now() < deadline, "jobs still queued: {q}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Preemption: a training task requeued (`scontrol requeue`: Slurm stops it and queues it
/// again) after its DQN's first checkpoint resumes from that checkpoint and ends with the model
/// of an uninterrupted local run.
fn a_requeued_training_task_resumes_to_the_same_model(c: &Cluster, dir: &Path) {
    let text = common::tiny(
        "evtiny",
        &[
            "name=req",
            "stages.dqn.episodes=400",
            "stages.dqn.checkpoint_every=20",
            "stages.dqn.eval_every=100",
            "stages.evaluate=~",
            "resources={memory_mb: 1000, time_min: 10}",
        ],
    );
    let (local, remote) = (dir.join("req-local"), dir.join("req-remote"));
    for d in [&local, &remote] {
        std::fs::create_dir_all(d).unwrap();
        std::fs::write(d.join("req.yaml"), &text).unwrap();
    }
    let (ok, _, err) = fovea(None, &["run"], &local.join("req.yaml"), &local.join("out"));
    assert!(ok, "{err}");
    let (file, out) = (remote.join("req.yaml"), remote.join("out"));
    let (ok, stdout, err) = fovea(Some(c), &["submit"], &file, &out);
    assert!(ok, "{err}");
    let id = stdout
        .split_whitespace()
        .nth(2)
        .and_then(|s| s.strip_suffix(':'))
        .unwrap_or_else(|| panic!("no job id in {stdout}"))
        .to_string();
    // Requeue once the first checkpoint is complete (its state file is written last), while
    // the DQN still trains.
    let ckpt = out.join("datasets/req/.dqn.checkpoint-00000020/checkpoint.json");
    let deadline = Instant::now() + Duration::from_secs(60);
    while !ckpt.exists() {
        assert!(Instant::now() < deadline, "no checkpoint: {}", queue(c));
        std::thread::sleep(Duration::from_millis(20));
    }
    let scontrol = |args: &[&str]| {
        let o = Command::new("scontrol")
            .env("SLURM_CONF", &c.conf)
            .args(args)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "scontrol {args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };
    let task = format!("{id}_0");
    scontrol(&["requeue", &task]);
    // A requeued job is held back a while (Reason=BeginTime) before it may start again; once
    // the requeue has settled there, let it start now.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let o = Command::new("squeue")
            .env("SLURM_CONF", &c.conf)
            .args(["-h", "-j", &task, "-o", "%T %r"])
            .output()
            .unwrap();
        if String::from_utf8_lossy(&o.stdout).contains("PENDING BeginTime") {
            break;
        }
        assert!(Instant::now() < deadline, "not requeued: {}", queue(c));
        std::thread::sleep(Duration::from_millis(100));
    }
    scontrol(&["update", &format!("JobId={task}"), "StartTime=now"]);
    wait_for_empty_queue(c, Instant::now() + Duration::from_secs(120));
    let log: String = std::fs::read_dir(out.join("logs/slurm"))
        .unwrap()
        .flatten()
        .map(|e| std::fs::read_to_string(e.path()).unwrap_or_default())
        .collect();
    assert!(log.contains("DUE TO JOB REQUEUE"), "{log}");
    assert!(
        log.contains("resuming from") && log.contains(".dqn.checkpoint-"),
        "the second start resumed from a checkpoint:\n{log}"
    );
    for f in [
        "dqn/model.safetensors",
        "dqn/target.safetensors",
        "dqn/eval.csv",
    ] {
        let read = |root: &Path| std::fs::read(root.join(format!("out/datasets/req/{f}")));
        assert_eq!(read(&local).unwrap(), read(&remote).unwrap(), "{f}");
    }
}
