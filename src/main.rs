//! The `fovea` command line: validate and run pipelines, inspect datasets, run benchmarks.

use clap::{Parser, Subcommand};
use std::path::PathBuf;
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
    /// Run a pipeline's stages in dependency order.
    Run {
        file: PathBuf,
        /// Output root (outputs go to DIR/datasets/<name>/ and DIR/reports/<name>/).
        #[arg(long, default_value = ".")]
        out: PathBuf,
        /// Replace stage folders even if they hold files fovea did not write.
        #[arg(long)]
        force: bool,
    },
    /// Describe a Parquet dataset (a file or a folder of files).
    Inspect { path: PathBuf },
    /// Compare two reports' metrics: every metric side by side with its change (B - A).
    Diff {
        /// A report folder (reports/<pipeline>/), an evaluate stage folder or a metrics.json.
        report_a: PathBuf,
        report_b: PathBuf,
        #[arg(long, value_enum, default_value = "table")]
        format: DiffFormat,
    },
    /// Throughput benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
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
    Frames {
        #[arg(long, default_value_t = 128)]
        resolution: u32,
        /// Thread counts to measure, comma-separated; the first is the baseline.
        #[arg(long, default_value = "1,2", value_delimiter = ',')]
        threads: Vec<usize>,
        #[arg(long, default_value_t = 40)]
        episodes: u32,
        #[arg(long, default_value_t = 100)]
        steps: u32,
    },
    /// Q-network timings (inference, batch forward, DQN training step), one JSON line per case
    /// with the keys of shared/bench/torch_reference.py.
    Net {
        #[arg(long, default_value_t = 128)]
        resolution: usize,
        #[arg(long, default_value_t = 64)]
        batch: usize,
        #[arg(long, default_value_t = 4)]
        actions: usize,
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
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<(), Box<dyn std::error::Error>> {
    match cli.command {
        Command::Validate { file } => {
            let p = fovea::pipeline::load(&file)?;
            println!(
                "{}: ok ({} stages: {})",
                file.display(),
                p.order.len(),
                p.order.join(" -> ")
            );
        }
        Command::Run { file, out, force } => {
            let p = fovea::pipeline::load(&file)?;
            let summaries = fovea::stage::run_pipeline(&p, &out, cli.quiet, force)?;
            for s in summaries {
                println!(
                    "{} ({}): {} rows in {:.1} s -> {}",
                    s.stage,
                    s.kind,
                    s.rows,
                    s.wall_s,
                    s.dir.display()
                );
            }
        }
        Command::Inspect { path } => {
            print!("{}", fovea::dataset::inspect(&path)?);
        }
        Command::Diff {
            report_a,
            report_b,
            format,
        } => {
            use fovea::report::diff;
            let rows = diff::rows(&diff::load(&report_a)?, &diff::load(&report_b)?);
            let format = match format {
                DiffFormat::Table => diff::Format::Table,
                DiffFormat::Markdown => diff::Format::Markdown,
                DiffFormat::Json => diff::Format::Json,
            };
            let (a, b) = (
                report_a.display().to_string(),
                report_b.display().to_string(),
            );
            print!("{}", diff::render(&rows, format, (&a, &b)));
        }
        Command::Bench {
            what:
                BenchCommand::Net {
                    resolution,
                    batch,
                    actions,
                    threads,
                    warmup,
                    iters,
                    cases,
                },
        } => {
            // candle sizes its element-wise pool from these on first use; set them while this
            // is still the only thread so `--threads` bounds every pool.
            for (key, value) in fovea::agent::bench::thread_env(threads) {
                std::env::set_var(key, value);
            }
            let opts = fovea::agent::bench::NetBenchOptions {
                resolution,
                batch,
                actions,
                threads,
                warmup,
                iters,
                cases,
            };
            fovea::agent::bench::run(&opts, |r| {
                if let Ok(line) = serde_json::to_string(r) {
                    println!("{line}");
                }
            })?;
        }
        Command::Bench {
            what:
                BenchCommand::Frames {
                    resolution,
                    threads,
                    episodes,
                    steps,
                },
        } => {
            use fovea::pipeline::config::*;
            let sim = SimulateConfig {
                episodes,
                steps_per_episode: steps,
                splits: Splits::default(),
                control_hz: 10.0,
                physics_substeps: 8,
                eye: EyeConfig::default(),
                instrument: InstrumentConfig::default(),
                microscope: MicroscopeConfig::default(),
                behaviour: BehaviourConfig::default(),
            };
            let render = RenderConfig {
                inputs: vec![],
                resolution,
                lighting: LightingConfig::default(),
                optics: OpticsConfig::default(),
                row_group_rows: 4096,
            };
            let seq = fovea::bench::breakdown(&sim, &render, 1)?;
            println!("{}", serde_json::to_string(&seq)?);
            let mut baseline = None;
            for t in threads {
                let r = fovea::bench::frames(&sim, &render, 1, t)?;
                let base = *baseline.get_or_insert(r.frames_per_s);
                let mut v = serde_json::to_value(&r)?;
                v["speedup_vs_first"] = serde_json::json!(r.frames_per_s / base);
                v["speedup_vs_sequential"] =
                    serde_json::json!(r.frames_per_s / seq.sequential_frames_per_s);
                println!("{v}");
            }
        }
    }
    Ok(())
}
