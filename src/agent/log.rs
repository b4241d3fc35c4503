//! Training logs as CSV: one [`EpisodeRow`] per training episode and one [`EvalRow`] per
//! periodic evaluation, each kind in its own file with a header line.
//!
//! The text goes through the crate's one CSV path, [`crate::dataset::csv`].
//! Files are replaced whole through [`crate::dataset::atomic::AtomicOutput`] (written under a
//! temporary name, synced, renamed), so a crash mid-write leaves the previous complete log, never
//! half a file. Floats are written with Rust's shortest round-trip formatting, so reading a log
//! back gives exactly the values written; a null (`Option::None`) is an empty field.

use crate::dataset::atomic::write_file;
use crate::dataset::csv::{field, opt, CsvError, CsvTable, CsvWriter};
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
        expected: String,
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

pub(crate) const STEP_HEADER: &str = "episode,step,offset_x_mm,offset_y_mm,offset_u_px,offset_v_px,marker_visible,action,random,oracle,reward,epsilon";
pub(crate) const EPISODE_HEADER: &str =
    "episode,reward_sum,length,mean_loss,epsilon,mean_max_q,terminated,truncated";
pub(crate) const EVAL_HEADER: &str = "episode,split,accuracy_vs_oracle,loss";

impl From<CsvError> for LogError {
    fn from(e: CsvError) -> Self {
        match e {
            CsvError::Header {
                path,
                found,
                expected,
            } => LogError::Header {
                path,
                found,
                expected,
            },
            CsvError::Line {
                path,
                line,
                message,
            } => LogError::Parse {
                path,
                line,
                message,
            },
        }
    }
}

/// The CSV text of step rows, header first.
pub(crate) fn steps_to_csv(rows: &[StepRow]) -> String {
    let mut w = CsvWriter::new(STEP_HEADER);
    for r in rows {
        w.row([
            field(r.episode),
            field(r.step),
            field(r.offset_x_mm),
            field(r.offset_y_mm),
            field(r.offset_u_px),
            field(r.offset_v_px),
            field(r.marker_visible),
            field(r.action),
            field(r.random),
            field(r.oracle),
            field(r.reward),
            field(r.epsilon),
        ]);
    }
    w.finish()
}

/// The CSV text of episode rows, header first, one line per row.
pub(crate) fn episodes_to_csv(rows: &[EpisodeRow]) -> String {
    let mut w = CsvWriter::new(EPISODE_HEADER);
    for r in rows {
        w.row([
            field(r.episode),
            field(r.reward_sum),
            field(r.length),
            opt(r.mean_loss),
            field(r.epsilon),
            opt(r.mean_max_q),
            field(r.terminated),
            field(r.truncated),
        ]);
    }
    w.finish()
}

/// The CSV text of evaluation rows, header first.
pub(crate) fn evals_to_csv(rows: &[EvalRow]) -> String {
    let mut w = CsvWriter::new(EVAL_HEADER);
    for r in rows {
        w.row([
            field(r.episode),
            field(r.split.name()),
            field(r.accuracy_vs_oracle),
            opt(r.loss),
        ]);
    }
    w.finish()
}

/// Parses the text [`steps_to_csv`] writes. `path` only labels errors.
pub(crate) fn steps_from_csv(text: &str, path: &Path) -> Result<Vec<StepRow>, LogError> {
    let t = CsvTable::parse_with_header(text, STEP_HEADER, path)?;
    t.rows()
        .map(|f| {
            Ok(StepRow {
                episode: f.get(0)?,
                step: f.get(1)?,
                offset_x_mm: f.get(2)?,
                offset_y_mm: f.get(3)?,
                offset_u_px: f.get(4)?,
                offset_v_px: f.get(5)?,
                marker_visible: f.get(6)?,
                action: f.get(7)?,
                random: f.get(8)?,
                oracle: f.get(9)?,
                reward: f.get(10)?,
                epsilon: f.get(11)?,
            })
        })
        .collect()
}

/// Parses the text [`episodes_to_csv`] writes. `path` only labels errors.
pub(crate) fn episodes_from_csv(text: &str, path: &Path) -> Result<Vec<EpisodeRow>, LogError> {
    let t = CsvTable::parse_with_header(text, EPISODE_HEADER, path)?;
    t.rows()
        .map(|f| {
            Ok(EpisodeRow {
                episode: f.get(0)?,
                reward_sum: f.get(1)?,
                length: f.get(2)?,
                mean_loss: f.opt(3)?,
                epsilon: f.get(4)?,
                mean_max_q: f.opt(5)?,
                terminated: f.get(6)?,
                truncated: f.get(7)?,
            })
        })
        .collect()
}

/// Parses the text [`evals_to_csv`] writes. `path` only labels errors.
pub(crate) fn evals_from_csv(text: &str, path: &Path) -> Result<Vec<EvalRow>, LogError> {
    let t = CsvTable::parse_with_header(text, EVAL_HEADER, path)?;
    t.rows()
        .map(|f| {
            Ok(EvalRow {
                episode: f.get(0)?,
                split: Split::from_name(f.text(1)).ok_or_else(|| f.error(1))?,
                accuracy_vs_oracle: f.get(2)?,
                loss: f.opt(3)?,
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
pub(crate) fn write_episodes(path: &Path, rows: &[EpisodeRow]) -> Result<(), LogError> {
    write_atomic(path, &episodes_to_csv(rows))
}

pub(crate) fn read_episodes(path: &Path) -> Result<Vec<EpisodeRow>, LogError> {
    episodes_from_csv(&read_text(path)?, path)
}

/// Writes (replacing) an evaluation log.
pub(crate) fn write_evals(path: &Path, rows: &[EvalRow]) -> Result<(), LogError> {
    write_atomic(path, &evals_to_csv(rows))
}

pub(crate) fn read_evals(path: &Path) -> Result<Vec<EvalRow>, LogError> {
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
    pub(crate) const EPISODES_FILE: &'static str = "episodes.csv";
    pub(crate) const EVALS_FILE: &'static str = "eval.csv";
    pub(crate) const STEPS_FILE: &'static str = "steps.csv";

    /// Writes `dir/episodes.csv`, `dir/eval.csv` and (when there are step rows)
    /// `dir/steps.csv`, each atomically.
    pub(crate) fn write(&self, dir: &Path) -> Result<(), LogError> {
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

    /// Rows whose field text covers every formatting case (nulls, `-0`, tiny, huge and
    /// non-finite floats, integer extremes), with the exact text the hand-written formatter
    /// produced before the logs went through `dataset::csv` (taken from that code's output):
    /// the logs' bytes must not change.
    #[test]
    fn csv_text_is_byte_identical_to_the_old_formatter_and_reads_back() {
        let episodes = vec![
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
                episode: u32::MAX,
                reward_sum: -3.0e-7,
                length: 0,
                mean_loss: Some(0.1 + 0.2),
                epsilon: 0.95,
                mean_max_q: Some(-1.5e10),
                terminated: true,
                truncated: false,
            },
            EpisodeRow {
                episode: 2,
                reward_sum: -0.0,
                length: 7,
                mean_loss: Some(1e21),
                epsilon: 5e-324,
                mean_max_q: Some(f64::INFINITY),
                terminated: true,
                truncated: true,
            },
            EpisodeRow {
                episode: 3,
                reward_sum: f64::MAX,
                length: 1,
                mean_loss: Some(f64::NAN),
                epsilon: 0.0,
                mean_max_q: Some(f64::NEG_INFINITY),
                terminated: false,
                truncated: false,
            },
        ];
        let evals = vec![
            EvalRow {
                episode: 10,
                split: Split::Train,
                accuracy_vs_oracle: 2.0 / 3.0,
                loss: Some(0.25),
            },
            EvalRow {
                episode: 10,
                split: Split::Val,
                accuracy_vs_oracle: 1.0,
                loss: None,
            },
            EvalRow {
                episode: 20,
                split: Split::Test,
                accuracy_vs_oracle: 0.0,
                loss: Some(1e-300),
            },
        ];
        let steps = vec![
            StepRow {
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
            },
            StepRow {
                episode: 1,
                step: 4,
                offset_x_mm: 123456789.5,
                offset_y_mm: -1e-5,
                offset_u_px: 0.0,
                offset_v_px: 1e16,
                marker_visible: false,
                action: 255,
                random: true,
                oracle: 0,
                reward: 0.1 + 0.2,
                epsilon: 1.0,
            },
        ];
        let old_episodes = "\
            episode,reward_sum,length,mean_loss,epsilon,mean_max_q,terminated,truncated\n\
            0,-12.345678901234567,30,,1,,false,true\n\
            4294967295,-0.0000003,0,0.30000000000000004,0.95,-15000000000,true,false\n\
            2,-0,7,1000000000000000000000,0.000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000005,inf,true,true\n\
            3,179769313486231570000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000,1,NaN,0,-inf,false,false\n\
        ";
        let old_evals = "\
            episode,split,accuracy_vs_oracle,loss\n\
            10,train,0.6666666666666666,0.25\n\
            10,val,1,\n\
            20,test,0,0.000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000001\n\
        ";
        let old_steps = "\
            episode,step,offset_x_mm,offset_y_mm,offset_u_px,offset_v_px,marker_visible,action,random,oracle,reward,epsilon\n\
            1,3,-0.125,0.3333333333333333,7.25,-2,true,2,false,3,-0.35,0.05\n\
            1,4,123456789.5,-0.00001,0,10000000000000000,false,255,true,0,0.30000000000000004,1\n\
        ";
        assert_eq!(episodes_to_csv(&episodes), old_episodes);
        assert_eq!(evals_to_csv(&evals), old_evals);
        assert_eq!(steps_to_csv(&steps), old_steps);
        // Read back to the same values, bit for bit (Debug shows `-0.0` and `NaN`, which
        // `==` would not tell apart or would never call equal).
        let p = Path::new("x.csv");
        let back = episodes_from_csv(old_episodes, p).unwrap();
        assert_eq!(format!("{back:?}"), format!("{episodes:?}"));
        assert!(back[2].reward_sum.is_sign_negative());
        assert_eq!(evals_from_csv(old_evals, p).unwrap(), evals);
        assert_eq!(steps_from_csv(old_steps, p).unwrap(), steps);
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
