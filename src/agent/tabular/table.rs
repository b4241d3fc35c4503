//! The Q-table: Eq. 10's update, epsilon-greedy acting, and its JSON file.

use super::{param, StateBins, TabularError};
use crate::agent::explore::choose;
use crate::dataset::atomic::write_file;
use crate::pipeline::limits::{GAMMA, TABULAR_LEARNING_RATE};
use crate::rng::FoveaRng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A Q-table, row-major `n_states x n_actions`, zero-initialised.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct TabularQ {
    pub(super) n_states: usize,
    pub(super) n_actions: usize,
    alpha: f64,
    gamma: f64,
    pub(super) q: Vec<f64>,
}

impl TabularQ {
    /// A zero table. `alpha` (Eq. 10's learning rate) and `gamma` as
    /// `pipeline::limits::TABULAR_LEARNING_RATE` and `pipeline::limits::GAMMA` allow.
    pub(crate) fn new(
        n_states: usize,
        n_actions: usize,
        alpha: f64,
        gamma: f64,
    ) -> Result<Self, TabularError> {
        param(
            "n_states",
            n_states as f64,
            n_states > 0,
            "must be at least 1",
        )?;
        param(
            "n_actions",
            n_actions as f64,
            n_actions > 0,
            "must be at least 1",
        )?;
        param(
            "alpha",
            alpha,
            TABULAR_LEARNING_RATE.allows_num(alpha),
            format!("must be {}", TABULAR_LEARNING_RATE.describe()),
        )?;
        param(
            "gamma",
            gamma,
            GAMMA.allows_num(gamma),
            format!("must be {}", GAMMA.describe()),
        )?;
        let len = n_states.checked_mul(n_actions).ok_or(TabularError::Param {
            name: "n_states * n_actions",
            value: f64::INFINITY,
            expected: "must fit in memory".to_string(),
        })?;
        Ok(TabularQ {
            n_states,
            n_actions,
            alpha,
            gamma,
            q: vec![0.0; len],
        })
    }

    pub(crate) fn n_actions(&self) -> usize {
        self.n_actions
    }

    /// Q-values of state `s` (panics if `s` is out of range, a caller bug).
    pub(crate) fn q_values(&self, s: usize) -> &[f64] {
        &self.q[s * self.n_actions..(s + 1) * self.n_actions]
    }

    /// `max_a Q(s, a)`.
    pub(crate) fn max_q(&self, s: usize) -> f64 {
        self.q_values(s)
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// Eq. 9 in state `s`: `(action, explored)`.
    pub(crate) fn act(&self, s: usize, epsilon: f64, rng: &mut FoveaRng) -> (usize, bool) {
        choose(self.q_values(s), epsilon, rng)
    }

    /// Eq. 10 for one transition; returns the TD error (target minus the old value). Only
    /// `terminated` drops the bootstrap term; pass `false` for a truncated step.
    pub(crate) fn update(
        &mut self,
        s: usize,
        a: usize,
        r: f64,
        s_next: usize,
        terminated: bool,
    ) -> f64 {
        let bootstrap = if terminated {
            0.0
        } else {
            self.gamma * self.max_q(s_next)
        };
        let i = s * self.n_actions + a;
        let td = r + bootstrap - self.q[i];
        self.q[i] += self.alpha * td;
        td
    }

    /// Writes the table (and the bins it was trained on, if any) as JSON, atomically.
    pub(crate) fn save_json(
        &self,
        path: &Path,
        bins: Option<&StateBins>,
    ) -> Result<(), TabularError> {
        let file = TableFile {
            format: TABLE_FORMAT.to_string(),
            n_states: self.n_states,
            n_actions: self.n_actions,
            alpha: self.alpha,
            gamma: self.gamma,
            bins: bins.copied(),
            q: self.q.chunks(self.n_actions).map(<[f64]>::to_vec).collect(),
        };
        let text = serde_json::to_string_pretty(&file).map_err(|source| TabularError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(write_file(path, text.as_bytes())?)
    }

    /// Reads what [`TabularQ::save_json`] wrote, checking its shape and values.
    pub(crate) fn load_json(path: &Path) -> Result<(TabularQ, Option<StateBins>), TabularError> {
        let text = std::fs::read_to_string(path).map_err(|source| TabularError::Io {
            path: path.to_path_buf(),
            op: "read",
            source,
        })?;
        let file: TableFile = serde_json::from_str(&text).map_err(|source| TabularError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        let bad = |message: String| TabularError::Contents {
            path: path.to_path_buf(),
            message,
        };
        if file.format != TABLE_FORMAT {
            return Err(bad(format!(
                "format `{}`, expected `{TABLE_FORMAT}`",
                file.format
            )));
        }
        let mut t = TabularQ::new(file.n_states, file.n_actions, file.alpha, file.gamma)?;
        if file.q.len() != file.n_states || file.q.iter().any(|r| r.len() != file.n_actions) {
            return Err(bad(format!(
                "table is not {} rows of {} values",
                file.n_states, file.n_actions
            )));
        }
        if let Some(b) = &file.bins {
            b.validate()?;
            if b.n_states() != file.n_states {
                return Err(bad(format!(
                    "bins give {} states, table has {}",
                    b.n_states(),
                    file.n_states
                )));
            }
        }
        t.q = file.q.into_iter().flatten().collect();
        if t.q.iter().any(|x| !x.is_finite()) {
            return Err(bad("non-finite Q-value".into()));
        }
        Ok((t, file.bins))
    }
}

const TABLE_FORMAT: &str = "fovea-tabular-q/1";

/// The JSON layout of a saved table.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TableFile {
    format: String,
    n_states: usize,
    n_actions: usize,
    alpha: f64,
    gamma: f64,
    bins: Option<StateBins>,
    /// One row per state.
    q: Vec<Vec<f64>>,
}
