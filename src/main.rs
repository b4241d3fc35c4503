//! The `fovea` command line: validate and run pipelines, inspect datasets, run benchmarks.

/// Large tensors on transparent huge pages (see `fovea::memory::HugePageAlloc`).
#[global_allocator]
static ALLOC: fovea::memory::HugePageAlloc = fovea::memory::HugePageAlloc;

use clap::{Parser, Subcommand};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "fovea",
    version,
    about = "Simulated microscope-assisted retinal surgery: scenes, labelled frames, datasets"
)]
struct Cli {
    /// Print no progress.
    #[arg(long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Check a pipeline file without running it.
    Validate { file: PathBuf },
    /// Run a pipeline's stages in dependency order, skipping those that are up to date
    /// (recorded in FILE's lock file, x.yaml -> x.lock.yaml).
    Run(RunArgs),
    /// List each stage as up to date or stale, with the reason (runs nothing).
    Status(StatusArgs),
    /// Check that all shards of a sharded run are present and consistent, and record the
    /// merged stages in the lock file.
    Merge(MergeArgs),
    /// Describe a Parquet dataset (a file or a folder of files).
    Inspect { path: PathBuf },
    /// Compare two reports' metrics: every metric side by side with its change (B - A).
    Diff(DiffArgs),
    /// Copy a finished run's results (metrics.json, predictions.parquet, report.md and its
    /// figures) into DEST/<pipeline>/, replacing an earlier copy, and rewrite the results page
    /// DEST.md from every run in DEST.
    Publish(PublishArgs),
    /// Submit a pipeline's out-of-date work (each variant of a sweep one job) to a cluster and
    /// return with the job ids; the jobs run `fovea run` with the same settings.
    Submit(SubmitArgs),
    /// Throughput benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
}

#[derive(clap::Args)]
struct RunArgs {
    file: PathBuf,
    /// Output root (outputs go to DIR/datasets/<name>/ and DIR/reports/<name>/).
    #[arg(long, default_value = ".")]
    out: PathBuf,
    /// Rerun every selected stage (or only STAGE, as --force=STAGE) even if up to date; a
    /// forced stage may replace a folder holding files fovea did not write.
    #[arg(long, num_args = 0..=1, require_equals = true, default_missing_value = "", value_name = "STAGE")]
    force: Option<String>,
    /// Run only this stage (repeatable); the others' outputs are used as they are.
    #[arg(long, value_name = "STAGE")]
    only: Vec<String>,
    /// Run this stage and the stages that depend on it.
    #[arg(long, value_name = "STAGE")]
    from: Option<String>,
    /// Run this stage and the stages it depends on.
    #[arg(long, value_name = "STAGE")]
    until: Option<String>,
    #[command(flatten)]
    settings: Settings,
    /// Make the K-th (from 0) of N equal slices of the simulate and render stages, in
    /// <stage>/shard=K/; `fovea merge` joins them.
    #[arg(long, value_name = "K/N")]
    shard: Option<fovea::store::Shard>,
    /// If another run of this pipeline is going on, wait for it instead of refusing.
    #[arg(long)]
    wait: bool,
}

#[derive(clap::Args)]
struct StatusArgs {
    file: PathBuf,
    #[arg(long, default_value = ".")]
    out: PathBuf,
    #[command(flatten)]
    settings: Settings,
}

#[derive(clap::Args)]
struct MergeArgs {
    file: PathBuf,
    #[arg(long, default_value = ".")]
    out: PathBuf,
    #[command(flatten)]
    settings: Settings,
    /// The number of shards expected (default: as the shards record).
    #[arg(long, value_name = "N")]
    shards: Option<u32>,
    #[arg(long)]
    wait: bool,
}

#[derive(clap::Args)]
struct DiffArgs {
    /// A report folder (reports/<pipeline>/), an evaluate stage folder or a metrics.json.
    report_a: PathBuf,
    report_b: PathBuf,
    #[arg(long, value_enum, default_value = "table")]
    format: DiffFormat,
}

#[derive(clap::Args)]
struct PublishArgs {
    file: PathBuf,
    #[arg(long, default_value = ".")]
    out: PathBuf,
    #[arg(long, default_value = "docs/results")]
    dest: PathBuf,
    /// If a run of this pipeline is going on, wait for it instead of refusing.
    #[arg(long)]
    wait: bool,
}

#[derive(clap::Args)]
struct SubmitArgs {
    file: PathBuf,
    /// Output root the jobs write (a folder every node sees).
    #[arg(long, default_value = ".")]
    out: PathBuf,
    #[command(flatten)]
    settings: Settings,
    #[arg(long, value_enum, default_value = "slurm")]
    executor: Executor,
    /// The partition (default: the cluster's default one).
    #[arg(long)]
    partition: Option<String>,
    /// Array tasks that may run at once.
    #[arg(long, default_value_t = 4)]
    max_parallel: u32,
    /// Write the job scripts and print the sbatch commands; submit nothing.
    #[arg(long)]
    dry_run: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum Executor {
    Slurm,
}

/// `-S PATH=VALUE` overrides.
#[derive(clap::Args)]
struct Settings {
    /// Override a value of the pipeline, type-checked like the file (repeatable), e.g.
    /// -S stages.train.learning_rate=3e-4.
    #[arg(short = 'S', long = "set", value_name = "PATH=VALUE")]
    set: Vec<String>,
    /// Of a `matrix:` sweep, only this variant (its name as the sweep prints it, e.g.
    /// quick-seeds-training_seed_3): one variant per job, in any order.
    #[arg(long, value_name = "NAME")]
    variant: Option<String>,
}

impl Settings {
    /// The pipeline file with the overrides applied (its matrix not yet expanded).
    fn pipeline(
        &self,
        file: &std::path::Path,
    ) -> Result<fovea::pipeline::Pipeline, Box<dyn std::error::Error>> {
        use fovea::pipeline::overrides;
        let p = fovea::pipeline::load(file)?;
        let settings = self
            .set
            .iter()
            .map(|s| overrides::Setting::parse(s))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(if settings.is_empty() {
            p
        } else {
            overrides::apply(&p, &settings)?
        })
    }

    /// The pipeline file with the overrides applied, expanded into its matrix variants.
    fn load(
        &self,
        file: &std::path::Path,
    ) -> Result<Vec<fovea::pipeline::overrides::Variant>, Box<dyn std::error::Error>> {
        use fovea::pipeline::overrides;
        let p = self.pipeline(file)?;
        let all = overrides::variants(&p)?;
        match &self.variant {
            None => Ok(all),
            Some(name) => match all.iter().position(|v| &v.name == name) {
                Some(i) => Ok(vec![all[i].clone()]),
                None => {
                    let names: Vec<&str> = all.iter().map(|v| v.name.as_str()).collect();
                    Err(format!(
                        "{}: no variant {name}; its variants: {}",
                        file.display(),
                        names.join(", ")
                    )
                    .into())
                }
            },
        }
    }
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum DiffFormat {
    Table,
    Markdown,
    Json,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Frames simulated + rendered + PNG-encoded + written per second.
    Frames(FramesArgs),
    /// Q-network timings (inference, batch forward, DQN training step), one JSON line per case
    /// with the keys of bench/torch_net.py.
    Net(NetArgs),
}

#[derive(clap::Args)]
struct FramesArgs {
    #[arg(long, default_value_t = 128)]
    resolution: u32,
    /// Thread counts to measure, comma-separated; the first is the baseline.
    #[arg(long, default_value = "1,2", value_delimiter = ',')]
    threads: Vec<usize>,
    #[arg(long, default_value_t = 40)]
    episodes: u32,
    #[arg(long, default_value_t = 100)]
    steps: u32,
}

#[derive(clap::Args)]
struct NetArgs {
    #[arg(long, default_value_t = 128)]
    resolution: usize,
    #[arg(long, default_value_t = 64)]
    batch: usize,
    #[arg(long, default_value_t = 4)]
    actions: usize,
    /// Filters of the three convolutions (Table 1: 32,64,128; quick.yaml: 16,32,64).
    #[arg(long, default_value = "32,64,128", value_delimiter = ',')]
    channels: Vec<usize>,
    /// Widths of the two dense layers (Table 1: 256,128; quick.yaml: 128,64).
    #[arg(long, default_value = "256,128", value_delimiter = ',')]
    dense: Vec<usize>,
    /// Operand precision: fp32, or bf16 (Intel AMX, fp32 accumulation); the reference's
    /// --dtype.
    #[arg(long, default_value = "fp32")]
    precision: String,
    /// Threads for every compute pool (rayon, gemm, candle's element-wise pool).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    /// Timed iterations (5x for infer_b1, as the reference).
    #[arg(long, default_value_t = 10)]
    iters: usize,
    #[arg(
        long,
        default_value = "infer_b1,forward_b,train_step",
        value_delimiter = ','
    )]
    cases: Vec<String>,
}

type CliResult = Result<(), Box<dyn std::error::Error>>;

fn main() -> ExitCode {
    // A closed stdout (`fovea status ... | head -2`) ends the process quietly, as `cat` or `ls`
    // do, instead of Rust's default of ignoring SIGPIPE and panicking in the next `println!`.
    #[cfg(unix)]
    // SAFETY: restores the default disposition of one signal before any thread exists; no
    // handler of ours is replaced.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// One function per subcommand: each resolves its arguments into the library's typed options,
/// then calls the library.
fn run(cli: Cli) -> CliResult {
    match cli.command {
        Command::Validate { file } => validate(&file),
        Command::Run(args) => run_pipeline(args, cli.quiet),
        Command::Status(args) => status(args),
        Command::Merge(args) => merge(args),
        Command::Inspect { path } => inspect(&path),
        Command::Diff(args) => diff(args),
        Command::Publish(args) => publish(args),
        Command::Submit(args) => submit(args),
        Command::Bench {
            what: BenchCommand::Net(args),
        } => bench_net(args),
        Command::Bench {
            what: BenchCommand::Frames(args),
        } => bench_frames(args),
    }
}

fn validate(file: &Path) -> CliResult {
    let p = fovea::pipeline::load(file)?;
    let sweep = match fovea::pipeline::overrides::variants(&p)?.len() {
        1 => String::new(),
        n => format!(", a matrix of {n} variants"),
    };
    println!(
        "{}: ok ({} stages: {}{sweep})",
        file.display(),
        p.order.len(),
        p.order.join(" -> ")
    );
    Ok(())
}

impl RunArgs {
    /// The engine's options for this run.
    fn options(&self, quiet: bool) -> fovea::engine::RunOptions {
        use fovea::engine::{Force, RunOptions, Selection};
        RunOptions {
            root: self.out.clone(),
            quiet,
            verbose: true,
            replace_foreign: false,
            lock_path: Some(fovea::engine::lock::lock_path_for(&self.file)),
            selection: Selection {
                only: self.only.clone(),
                from: self.from.clone(),
                until: self.until.clone(),
            },
            force: match &self.force {
                None => Force::None,
                Some(s) if s.is_empty() => Force::All,
                Some(s) => Force::Stage(s.clone()),
            },
            shard: self.shard,
            wait: self.wait,
        }
    }
}

fn run_pipeline(args: RunArgs, quiet: bool) -> CliResult {
    let variants = args.settings.load(&args.file)?;
    let pipelines: Vec<_> = variants.iter().map(|v| v.pipeline.clone()).collect();
    // candle's element-wise pool and gemm size themselves from these on first use: set
    // them while this is the only thread, so `threads` bounds those pools too.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        set_thread_env(pipelines[0].config.threads);
    }
    let report = fovea::engine::run(&pipelines, &args.options(quiet))?;
    let qualified = pipelines.len() > 1;
    for (pipeline, s) in &report.summaries {
        let name = if qualified {
            format!("{pipeline}/{}", s.stage)
        } else {
            s.stage.clone()
        };
        println!(
            "{name} ({}): {} rows in {:.1} s -> {}",
            s.kind,
            s.rows,
            s.wall_s,
            s.dir.display()
        );
    }
    if qualified {
        let table = fovea::engine::table::compare(&variants, &args.out);
        let base = fovea::pipeline::load(&args.file)?;
        let path = fovea::store::Outputs::new(&args.out, &base.config.name).matrix_table();
        fovea::dataset::atomic::write_file(&path, table.to_csv().as_bytes())?;
        println!("\n{}-> {}", table.to_text(), path.display());
        use fovea::stage::seeds::{summarise, Outcome};
        match summarise(&base, &variants, &args.out).map_err(|e| e.to_string())? {
            Outcome::Written(dir) => {
                println!("seeds aggregate -> {}", dir.join("seeds.md").display())
            }
            Outcome::Waiting(v) => println!("seeds aggregate: waiting for {}", v.join(", ")),
            Outcome::NotASeedsSweep => {}
        }
    }
    Ok(())
}

/// Sets the thread-count variables of every compute pool (rayon, gemm, candle's element-wise
/// pool), which size themselves from them on first use; call it while this is the only thread.
fn set_thread_env(threads: usize) {
    for (key, value) in fovea::agent::bench::thread_env(threads) {
        std::env::set_var(key, value);
    }
}

fn status(args: StatusArgs) -> CliResult {
    let variants = args.settings.load(&args.file)?;
    let pipelines: Vec<_> = variants.into_iter().map(|v| v.pipeline).collect();
    let opts = fovea::engine::RunOptions {
        root: args.out,
        lock_path: Some(fovea::engine::lock::lock_path_for(&args.file)),
        ..Default::default()
    };
    for d in fovea::engine::status(&pipelines, &opts)? {
        let line = d.to_string();
        match d.action {
            fovea::engine::Action::Run(_) => {
                let (stage, why) = line.split_once(": ").unwrap_or((&line, ""));
                println!("{stage}: stale, {why}");
            }
            _ => println!("{line}"),
        }
    }
    Ok(())
}

fn merge(args: MergeArgs) -> CliResult {
    let variants = args.settings.load(&args.file)?;
    let pipelines: Vec<_> = variants.into_iter().map(|v| v.pipeline).collect();
    let opts = fovea::engine::merge::MergeOptions {
        root: args.out,
        lock_path: fovea::engine::lock::lock_path_for(&args.file),
        shards: args.shards,
        wait: args.wait,
    };
    for m in fovea::engine::merge::merge(&pipelines, &opts)? {
        println!(
            "{}/{}: {} shards, {} rows merged",
            m.pipeline, m.stage, m.shards, m.rows
        );
    }
    Ok(())
}

fn inspect(path: &Path) -> CliResult {
    // A stage folder is read as its manifest lists it (a merged sharded stage keeps its files
    // in `shard=K/`); any other file or folder as it is.
    let files = fovea::store::dataset_files(path)?;
    let summary = if files.is_empty() {
        fovea::dataset::inspect(path)?
    } else {
        fovea::dataset::inspect_files(path, &files)?
    };
    print!("{summary}");
    // A stage folder's files are checked against the sizes and BLAKE3 its manifest recorded.
    if let Some(integrity) = fovea::store::verify(path)? {
        if !integrity.damaged.is_empty() {
            return Err(format!(
                "{}: {} of the files its manifest lists are not as recorded:\n  {}",
                path.display(),
                integrity.damaged.len(),
                integrity.damaged.join("\n  ")
            )
            .into());
        }
        println!(
            "integrity: all {} listed files have their recorded size and BLAKE3",
            integrity.intact
        );
    }
    Ok(())
}

fn publish(args: PublishArgs) -> CliResult {
    let pipeline = fovea::pipeline::load(&args.file)?;
    let opts = fovea::engine::publish::PublishOptions {
        root: args.out,
        lock_path: fovea::engine::lock::lock_path_for(&args.file),
        page: args.dest.with_extension("md"),
        dest: args.dest,
        wait: args.wait,
    };
    let dir = if pipeline.config.matrix.is_empty() {
        fovea::engine::publish::publish(&pipeline, &opts)?
    } else {
        let variants: Vec<_> = fovea::pipeline::overrides::variants(&pipeline)?
            .into_iter()
            .map(|v| v.pipeline)
            .collect();
        let seeds = fovea::store::Outputs::new(&opts.root, &pipeline.config.name).seeds_summary();
        if !seeds.join("seeds.json").is_file() {
            return Err(format!(
                "{}: a sweep is published with its seeds aggregate ({}), which `fovea run` of \
                 a matrix over training_seed alone writes when every variant is evaluated",
                args.file.display(),
                seeds.display()
            )
            .into());
        }
        fovea::engine::publish::publish_seeds(&pipeline.config.name, &variants, &seeds, &opts)?
    };
    println!("published {} and {}", dir.display(), opts.page.display());
    Ok(())
}

fn submit(args: SubmitArgs) -> CliResult {
    let Executor::Slurm = args.executor;
    let abs = |p: &Path| std::path::absolute(p).map_err(|e| format!("{}: {e}", p.display()));
    let file = abs(&args.file)?;
    if args.settings.variant.is_some() {
        return Err("submit: --variant is for `fovea run`; submit plans every variant".into());
    }
    let base = args.settings.pipeline(&file)?;
    let variants = fovea::pipeline::overrides::variants(&base)?;
    let opts = fovea::engine::submit::SubmitOptions {
        root: abs(&args.out)?,
        lock_path: fovea::engine::lock::lock_path_for(&file),
        file,
        settings: args.settings.set.clone(),
        fovea: std::env::current_exe()?,
        partition: args.partition,
        max_parallel: args.max_parallel,
        dry_run: args.dry_run,
    };
    let jobs = fovea::engine::submit::submit(&base, &variants, &opts)?;
    if jobs.is_empty() {
        println!("every stage of every variant is up to date: nothing to submit");
    }
    for j in &jobs {
        println!(
            "{} {}: {}",
            if args.dry_run {
                "would submit"
            } else {
                "submitted job"
            },
            j.id,
            j.what
        );
        if args.dry_run {
            println!("  sbatch {}", j.args.join(" "));
        }
    }
    Ok(())
}

fn diff(args: DiffArgs) -> CliResult {
    use fovea::report::diff;
    let rows = diff::rows(&diff::load(&args.report_a)?, &diff::load(&args.report_b)?);
    let format = match args.format {
        DiffFormat::Table => diff::Format::Table,
        DiffFormat::Markdown => diff::Format::Markdown,
        DiffFormat::Json => diff::Format::Json,
    };
    let (a, b) = (
        args.report_a.display().to_string(),
        args.report_b.display().to_string(),
    );
    print!("{}", diff::render(&rows, format, (&a, &b)));
    Ok(())
}

impl NetArgs {
    /// The benchmark's options, the precision and the layer widths parsed.
    fn options(self) -> Result<fovea::agent::bench::NetBenchOptions, Box<dyn std::error::Error>> {
        let Some(precision) = fovea::nn::Precision::from_name(&self.precision) else {
            return Err(format!("--precision {}: expected fp32 or bf16", self.precision).into());
        };
        let (Ok(channels), Ok(dense)) = (
            <[usize; 3]>::try_from(self.channels.as_slice()),
            <[usize; 2]>::try_from(self.dense.as_slice()),
        ) else {
            return Err("--channels takes three widths and --dense two, comma-separated".into());
        };
        Ok(fovea::agent::bench::NetBenchOptions {
            resolution: self.resolution,
            batch: self.batch,
            actions: self.actions,
            channels,
            dense,
            precision,
            threads: self.threads,
            warmup: self.warmup,
            iters: self.iters,
            cases: self.cases,
        })
    }
}

fn bench_net(args: NetArgs) -> CliResult {
    let opts = args.options()?;
    // Before any pool exists, so `--threads` bounds every pool.
    set_thread_env(opts.threads);
    fovea::agent::bench::run(&opts, |r| {
        if let Ok(line) = serde_json::to_string(r) {
            println!("{line}");
        }
    })?;
    Ok(())
}

fn bench_frames(args: FramesArgs) -> CliResult {
    use fovea::pipeline::config::{RenderConfig, SimulateConfig};
    let sim = SimulateConfig::with_defaults(args.episodes, args.steps);
    let render = RenderConfig::with_defaults(vec![], args.resolution);
    let seq = fovea::bench::breakdown(&sim, &render, 1)?;
    println!("{}", serde_json::to_string(&seq)?);
    let mut baseline = None;
    for t in args.threads {
        let r = fovea::bench::frames(&sim, &render, 1, t)?;
        let base = *baseline.get_or_insert(r.frames_per_s);
        let mut v = serde_json::to_value(&r)?;
        v["speedup_vs_first"] = serde_json::json!(r.frames_per_s / base);
        v["speedup_vs_sequential"] =
            serde_json::json!(r.frames_per_s / seq.sequential_frames_per_s);
        println!("{v}");
    }
    Ok(())
}
