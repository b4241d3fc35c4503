//! Training logs as CSV: one [`EpisodeRow`] per training episode and one [`EvalRow`] per
//! periodic evaluation, each kind in its own file with a header line.
//!
//! Files are replaced whole through [`crate::dataset::atomic::AtomicOutput`] (written under a
//! temporary name, synced, renamed), so a crash mid-write leaves the previous complete log, never
//! half a file. Floats are written with Rust's shortest round-trip formatting, so reading a log
//! back gives exactly the values written; a null (`Option::None`) is an empty field.

use crate::dataset::atomic::write_file;
use crate::dataset::{DatasetError, Split};
use std::path::{Path, PathBuf};

/// Why a log could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error(transparent)]
    Output(#[from] DatasetError),
    #[error("{path}: {op}: {source}")]
    Io {
        path: PathBuf,
        op: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: header is `{found}`, expected `{expected}`")]
    Header {
        path: PathBuf,
        found: String,
        expected: &'static str,
    },
    #[error("{path} line {line}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

/// One training episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRow {
    /// Episode index within the run, from 0.
    pub episode: u32,
    /// Sum of the episode's Eq. 8 rewards, mm (undiscounted).
    pub reward_sum: f64,
    /// Steps taken.
    pub length: u32,
    /// Mean training loss over the episode's updates (null when none ran, e.g. while the replay
    /// buffer warms up; tabular Q-learning logs the mean squared TD error).
    pub mean_loss: Option<f64>,
    /// Epsilon in force at the episode's first step.
    pub epsilon: f64,
    /// Mean over the episode's steps of `max_a Q(s, a)` (null when not computed).
    pub mean_max_q: Option<f64>,
    pub terminated: bool,
    pub truncated: bool,
}

/// One evaluation of the current policy.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalRow {
    /// Training episodes completed when the evaluation ran.
    pub episode: u32,
    pub split: Split,
    /// Share of evaluated states where the greedy action equals the oracle's, [0, 1].
    pub accuracy_vs_oracle: f64,
    /// Mean loss on the evaluated data (null when the agent has no loss to report).
    pub loss: Option<f64>,
}

/// One training step: the state the agent acted from and what it did (the data of the paper's
/// Figs 14, 16, 17 and 19 for the training run).
#[derive(Debug, Clone, PartialEq)]
pub struct StepRow {
    pub episode: u32,
    /// Step within the episode, from 0.
    pub step: u32,
    /// Marker centre minus field-of-view centre in the retina plane, mm.
    pub offset_x_mm: f64,
    pub offset_y_mm: f64,
    /// Marker ellipse centre minus image centre, px (u right, v down).
    pub offset_u_px: f64,
    pub offset_v_px: f64,
    /// Whether the marker centre imaged inside the field stop.
    pub marker_visible: bool,
    pub action: u8,
    /// Whether the action was an exploration draw (epsilon) rather than the greedy one.
    pub random: bool,
    /// The oracle's action for the state.
    pub oracle: u8,
    /// Eq. 8 reward received after the action, mm (before any lost-marker penalty).
    pub reward: f64,
    /// Epsilon in force at the step.
    pub epsilon: f64,
}

pub const STEP_HEADER: &str = "episode,step,offset_x_mm,offset_y_mm,offset_u_px,offset_v_px,marker_visible,action,random,oracle,reward,epsilon";

/// The CSV text of step rows, header first.
pub fn steps_to_csv(rows: &[StepRow]) -> String {
    let mut s = String::with_capacity(96 * (rows.len() + 1));
    s.push_str(STEP_HEADER);
    s.push('\n');
    for r in rows {
        s.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.episode,
            r.step,
            r.offset_x_mm,
            r.offset_y_mm,
            r.offset_u_px,
            r.offset_v_px,
            r.marker_visible,
            r.action,
            r.random,
            r.oracle,
            r.reward,
            r.epsilon
        ));
    }
    s
}

/// Parses the text [`steps_to_csv`] writes. `path` only labels errors.
pub fn steps_from_csv(text: &str, path: &Path) -> Result<Vec<StepRow>, LogError> {
    records(text, STEP_HEADER, path)?
        .into_iter()
        .map(|(line, f)| {
            let p = Fields { path, line };
            Ok(StepRow {
                episode: p.parse("episode", f[0])?,
                step: p.parse("step", f[1])?,
                offset_x_mm: p.parse("offset_x_mm", f[2])?,
                offset_y_mm: p.parse("offset_y_mm", f[3])?,
                offset_u_px: p.parse("offset_u_px", f[4])?,
                offset_v_px: p.parse("offset_v_px", f[5])?,
                marker_visible: p.parse("marker_visible", f[6])?,
                action: p.parse("action", f[7])?,
                random: p.parse("random", f[8])?,
                oracle: p.parse("oracle", f[9])?,
                reward: p.parse("reward", f[10])?,
                epsilon: p.parse("epsilon", f[11])?,
            })
        })
        .collect()
}

pub const EPISODE_HEADER: &str =
    "episode,reward_sum,length,mean_loss,epsilon,mean_max_q,terminated,truncated";
pub const EVAL_HEADER: &str = "episode,split,accuracy_vs_oracle,loss";

fn opt(x: Option<f64>) -> String {
    x.map_or_else(String::new, |v| v.to_string())
}

/// The CSV text of episode rows, header first, one line per row.
pub fn episodes_to_csv(rows: &[EpisodeRow]) -> String {
    let mut s = String::with_capacity(64 * (rows.len() + 1));
    s.push_str(EPISODE_HEADER);
    s.push('\n');
    for r in rows {
        s.push_str(&format!(
            "{},{},{},{},{},{},{},{}\n",
            r.episode,
            r.reward_sum,
            r.length,
            opt(r.mean_loss),
            r.epsilon,
            opt(r.mean_max_q),
            r.terminated,
            r.truncated
        ));
    }
    s
}

/// The CSV text of evaluation rows, header first.
pub fn evals_to_csv(rows: &[EvalRow]) -> String {
    let mut s = String::with_capacity(40 * (rows.len() + 1));
    s.push_str(EVAL_HEADER);
    s.push('\n');
    for r in rows {
        s.push_str(&format!(
            "{},{},{},{}\n",
            r.episode,
            r.split.name(),
            r.accuracy_vs_oracle,
            opt(r.loss)
        ));
    }
    s
}

/// Splits a CSV text into checked records of `columns` fields, after the expected header.
/// `path` only labels errors.
fn records<'a>(
    text: &'a str,
    header: &'static str,
    path: &Path,
) -> Result<Vec<(usize, Vec<&'a str>)>, LogError> {
    let mut lines = text.lines();
    let found = lines.next().unwrap_or("");
    if found.trim_end() != header {
        return Err(LogError::Header {
            path: path.to_path_buf(),
            found: found.to_string(),
            expected: header,
        });
    }
    let columns = header.split(',').count();
    let mut out = Vec::new();
    for (i, line) in lines.enumerate() {
        let line = line.trim_end();
        if line.is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').collect();
        if fields.len() != columns {
            return Err(LogError::Parse {
                path: path.to_path_buf(),
                line: i + 2,
                message: format!("{} fields, expected {columns}", fields.len()),
            });
        }
        out.push((i + 2, fields));
    }
    Ok(out)
}

/// Parses fields of one line, naming the line and column in errors.
struct Fields<'a> {
    path: &'a Path,
    line: usize,
}

impl Fields<'_> {
    fn err(&self, column: &str, value: &str) -> LogError {
        LogError::Parse {
            path: self.path.to_path_buf(),
            line: self.line,
            message: format!("column {column}: cannot parse `{value}`"),
        }
    }

    fn parse<T: std::str::FromStr>(&self, column: &str, v: &str) -> Result<T, LogError> {
        v.parse().map_err(|_| self.err(column, v))
    }

    fn opt_f64(&self, column: &str, v: &str) -> Result<Option<f64>, LogError> {
        if v.is_empty() {
            Ok(None)
        } else {
            self.parse(column, v).map(Some)
        }
    }
}

/// Parses the text [`episodes_to_csv`] writes. `path` only labels errors.
pub fn episodes_from_csv(text: &str, path: &Path) -> Result<Vec<EpisodeRow>, LogError> {
    records(text, EPISODE_HEADER, path)?
        .into_iter()
        .map(|(line, f)| {
            let p = Fields { path, line };
            Ok(EpisodeRow {
                episode: p.parse("episode", f[0])?,
                reward_sum: p.parse("reward_sum", f[1])?,
                length: p.parse("length", f[2])?,
                mean_loss: p.opt_f64("mean_loss", f[3])?,
                epsilon: p.parse("epsilon", f[4])?,
                mean_max_q: p.opt_f64("mean_max_q", f[5])?,
                terminated: p.parse("terminated", f[6])?,
                truncated: p.parse("truncated", f[7])?,
            })
        })
        .collect()
}

/// Parses the text [`evals_to_csv`] writes. `path` only labels errors.
pub fn evals_from_csv(text: &str, path: &Path) -> Result<Vec<EvalRow>, LogError> {
    records(text, EVAL_HEADER, path)?
        .into_iter()
        .map(|(line, f)| {
            let p = Fields { path, line };
            Ok(EvalRow {
                episode: p.parse("episode", f[0])?,
                split: Split::from_name(f[1]).ok_or_else(|| p.err("split", f[1]))?,
                accuracy_vs_oracle: p.parse("accuracy_vs_oracle", f[2])?,
                loss: p.opt_f64("loss", f[3])?,
            })
        })
        .collect()
}

/// Replaces `path` with `text` atomically (temp name, sync, rename), creating its folder.
fn write_atomic(path: &Path, text: &str) -> Result<(), LogError> {
    Ok(write_file(path, text.as_bytes())?)
}

fn read_text(path: &Path) -> Result<String, LogError> {
    std::fs::read_to_string(path).map_err(|source| LogError::Io {
        path: path.to_path_buf(),
        op: "read",
        source,
    })
}

/// Writes (replacing) an episode log.
pub fn write_episodes(path: &Path, rows: &[EpisodeRow]) -> Result<(), LogError> {
    write_atomic(path, &episodes_to_csv(rows))
}

pub fn read_episodes(path: &Path) -> Result<Vec<EpisodeRow>, LogError> {
    episodes_from_csv(&read_text(path)?, path)
}

/// Writes (replacing) an evaluation log.
pub fn write_evals(path: &Path, rows: &[EvalRow]) -> Result<(), LogError> {
    write_atomic(path, &evals_to_csv(rows))
}

pub fn read_evals(path: &Path) -> Result<Vec<EvalRow>, LogError> {
    evals_from_csv(&read_text(path)?, path)
}

/// A run's whole log, kept in memory and written whole (a row is ~60-100 bytes, so even the
/// paper's 1000 episodes of steps are a few MB).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrainingLog {
    pub episodes: Vec<EpisodeRow>,
    pub evals: Vec<EvalRow>,
    /// Every training step; empty for agents that do not log steps (tabular), and then no
    /// `steps.csv` is written.
    pub steps: Vec<StepRow>,
}

impl TrainingLog {
    pub const EPISODES_FILE: &'static str = "episodes.csv";
    pub const EVALS_FILE: &'static str = "eval.csv";
    pub const STEPS_FILE: &'static str = "steps.csv";

    /// Writes `dir/episodes.csv`, `dir/eval.csv` and (when there are step rows)
    /// `dir/steps.csv`, each atomically.
    pub fn write(&self, dir: &Path) -> Result<(), LogError> {
        write_episodes(&dir.join(Self::EPISODES_FILE), &self.episodes)?;
        write_evals(&dir.join(Self::EVALS_FILE), &self.evals)?;
        if !self.steps.is_empty() {
            write_atomic(&dir.join(Self::STEPS_FILE), &steps_to_csv(&self.steps))?;
        }
        Ok(())
    }

    /// Reads what [`TrainingLog::write`] wrote (no `steps.csv`: no step rows).
    pub fn read(dir: &Path) -> Result<Self, LogError> {
        let steps_path = dir.join(Self::STEPS_FILE);
        let steps = if steps_path.exists() {
            steps_from_csv(&read_text(&steps_path)?, &steps_path)?
        } else {
            Vec::new()
        };
        Ok(TrainingLog {
            episodes: read_episodes(&dir.join(Self::EPISODES_FILE))?,
            evals: read_evals(&dir.join(Self::EVALS_FILE))?,
            steps,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("fovea-agent-log-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn sample_log() -> TrainingLog {
        TrainingLog {
            episodes: vec![
                EpisodeRow {
                    episode: 0,
                    reward_sum: -12.345678901234567,
                    length: 30,
                    mean_loss: None,
                    epsilon: 1.0,
                    mean_max_q: None,
                    terminated: false,
                    truncated: true,
                },
                EpisodeRow {
                    episode: 1,
                    reward_sum: -3.0e-7,
                    length: 7,
                    mean_loss: Some(0.1 + 0.2),
                    epsilon: 0.95,
                    mean_max_q: Some(-1.5e10),
                    terminated: true,
                    truncated: false,
                },
            ],
            evals: vec![
                EvalRow {
                    episode: 10,
                    split: Split::Val,
                    accuracy_vs_oracle: 2.0 / 3.0,
                    loss: Some(0.25),
                },
                EvalRow {
                    episode: 10,
                    split: Split::Test,
                    accuracy_vs_oracle: 0.5,
                    loss: None,
                },
            ],
            steps: vec![StepRow {
                episode: 1,
                step: 3,
                offset_x_mm: -0.125,
                offset_y_mm: 1.0 / 3.0,
                offset_u_px: 7.25,
                offset_v_px: -2.0,
                marker_visible: true,
                action: 2,
                random: false,
                oracle: 3,
                reward: -0.35,
                epsilon: 0.05,
            }],
        }
    }

    #[test]
    fn csv_text_has_header_and_nulls_as_empty_fields() {
        let log = sample_log();
        let text = episodes_to_csv(&log.episodes);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], EPISODE_HEADER);
        assert_eq!(lines[1], "0,-12.345678901234567,30,,1,,false,true");
        assert_eq!(lines.len(), 3);
        let text = evals_to_csv(&log.evals);
        assert_eq!(text.lines().nth(2), Some("10,test,0.5,"));
    }

    #[test]
    fn logs_round_trip_exactly_through_files() {
        let dir = scratch("roundtrip");
        let log = sample_log();
        log.write(&dir).unwrap();
        assert_eq!(TrainingLog::read(&dir).unwrap(), log);
        // Rewriting replaces whole files and leaves no temporary names behind.
        let mut longer = log.clone();
        longer.episodes.push(EpisodeRow {
            episode: 2,
            ..log.episodes[0].clone()
        });
        longer.write(&dir).unwrap();
        assert_eq!(TrainingLog::read(&dir).unwrap(), longer);
        let mut names: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, vec!["episodes.csv", "eval.csv", "steps.csv"]);
        // An empty log is a header alone and reads back empty.
        std::fs::remove_file(dir.join("steps.csv")).unwrap();
        TrainingLog::default().write(&dir).unwrap();
        assert_eq!(TrainingLog::read(&dir).unwrap(), TrainingLog::default());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn malformed_logs_are_errors_with_line_numbers() {
        let p = Path::new("x.csv");
        let bad_header = "episode,reward\n0,1\n";
        assert!(matches!(
            episodes_from_csv(bad_header, p),
            Err(LogError::Header { .. })
        ));
        let text = format!("{EPISODE_HEADER}\n0,-1,3,,0.5,,false,true\n1,-1,x,,0.5,,false,true\n");
        match episodes_from_csv(&text, p) {
            Err(LogError::Parse { line, message, .. }) => {
                assert_eq!(line, 3);
                assert!(message.contains("length"), "{message}");
            }
            other => panic!("{other:?}"),
        }
        let text = format!("{EVAL_HEADER}\n1,training,0.5,\n");
        assert!(matches!(
            evals_from_csv(&text, p),
            Err(LogError::Parse { line: 2, .. })
        ));
        let text = format!("{EVAL_HEADER}\n1,val,0.5\n");
        assert!(matches!(
            evals_from_csv(&text, p),
            Err(LogError::Parse { line: 2, .. })
        ));
        assert!(matches!(
            read_evals(Path::new("/nonexistent/fovea/eval.csv")),
            Err(LogError::Io { .. })
        ));
    }
}
