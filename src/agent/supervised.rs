//! The supervised baseline (behaviour cloning): the paper's network trained with cross-entropy
//! on the oracle's labels of the render stage's train-split frames, early-stopped on the val
//! split's accuracy. It is not the paper's method: it shows what a learner that sees one frame
//! can reach when it is told the answer, a reference line for the DQN.
//!
//! Every draw (the epoch's shuffle, the dropout masks) comes from the seed and the epoch or
//! step index, so a seed and a thread count fix the result.

use super::dqn::EvalSet;
use super::explore::greedy;
use super::log::{EvalRow, TrainingLog};
use super::observation::{observation, previous_action as previous_action_of};
use super::replay::Frame;
use super::training::TrainingHooks;
use super::{Adam, AdamConfig, AgentError, NetConfig, QNet, Result};
use crate::dataset::{FrameRecord, Split};
use crate::nn::Precision;
use crate::pipeline::config::TrainConfig;
use crate::rng::{derive_seed, episode_rng};
use rand::RngExt;

/// Frames with the oracle's label of each.
#[derive(Debug, Clone, Default)]
pub(crate) struct LabelledFrames {
    pub frames: Vec<Frame>,
    pub labels: Vec<usize>,
}

impl LabelledFrames {
    /// Every frame of one render split's `rows` with the oracle's label, as a network that does
    /// (`previous_action`) or does not take the previous action reads it.
    pub(crate) fn of_rows(
        rows: &[FrameRecord],
        previous_action: bool,
    ) -> std::result::Result<Self, String> {
        let mut out = LabelledFrames::default();
        for (i, r) in rows.iter().enumerate() {
            let rgb = crate::render::decode_png(&r.png)
                .map_err(|e| format!("episode {} step {}: {e}", r.state.episode, r.state.step))?;
            let previous = previous_action_of(rows, i);
            out.frames
                .push(observation(rgb, previous, previous_action).into());
            out.labels.push(r.state.oracle_action as usize);
        }
        Ok(out)
    }

    fn views(&self, idx: &[usize]) -> (Vec<&[u8]>, Vec<usize>) {
        (
            idx.iter().map(|&i| &self.frames[i][..]).collect(),
            idx.iter().map(|&i| self.labels[i]).collect(),
        )
    }

    /// Greedy accuracy against the labels and the mean cross-entropy, in eval mode.
    pub(crate) fn score(&self, net: &QNet) -> Result<(f64, f64)> {
        let n = self.frames.len();
        if n == 0 {
            return Err(AgentError::Config("no labelled frames to score".into()));
        }
        let (mut agree, mut loss) = (0usize, 0.0f64);
        let all: Vec<usize> = (0..n).collect();
        for chunk in all.chunks(64) {
            let (views, labels) = self.views(chunk);
            let q = net.q_values(&views)?;
            agree += q
                .iter()
                .zip(&labels)
                .filter(|(q, &l)| greedy(q) == l)
                .count();
            loss += net.cross_entropy_loss(&views, &labels)? * chunk.len() as f64;
        }
        Ok((agree as f64 / n as f64, loss / n as f64))
    }
}

/// How long and how the supervised learner trains.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SupervisedRun {
    /// At most this many passes over the train frames.
    pub max_epochs: u32,
    /// Stop after this many epochs without a better val accuracy.
    pub patience: u32,
    pub batch_size: usize,
    pub max_grad_norm: Option<f64>,
    pub seed: u64,
    /// `train.augment`: the batches' frames augmented (`agent::augment`), each its own draw.
    pub augment: Option<crate::pipeline::config::AugmentConfig>,
}

/// One epoch's figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Epoch {
    /// Epochs completed, from 1.
    pub epoch: u32,
    /// Mean training cross-entropy over the epoch's steps (with dropout).
    pub train_loss: f64,
    pub val_accuracy: f64,
    pub val_loss: f64,
}

/// Trains `net` on `train`, scoring `val` after every epoch, and leaves in `best` the weights
/// of the epoch with the highest val accuracy (the first such epoch on a tie). `on_epoch` sees
/// each epoch as it ends. Returns the epochs run.
pub(crate) fn train(
    net: &mut QNet,
    best: &mut QNet,
    opt: &mut Adam,
    train: &LabelledFrames,
    val: &LabelledFrames,
    run: SupervisedRun,
    on_epoch: &mut dyn FnMut(&Epoch, &QNet) -> Result<()>,
) -> Result<Vec<Epoch>> {
    if train.frames.is_empty() || train.frames.len() != train.labels.len() {
        return Err(AgentError::Config(format!(
            "supervised training needs labelled frames, got {} frames and {} labels",
            train.frames.len(),
            train.labels.len()
        )));
    }
    let batch = run.batch_size.max(1);
    let augment = run
        .augment
        .as_ref()
        .and_then(|a| super::augment::Augment::new(a, net.config().resolution));
    let mut epochs = Vec::new();
    let mut best_accuracy = f64::NEG_INFINITY;
    let mut since_best = 0u32;
    let mut step = 0u64;
    for e in 0..run.max_epochs {
        let mut order: Vec<usize> = (0..train.frames.len()).collect();
        let mut shuffle = episode_rng(run.seed, "supervised-epoch", e as u64);
        for i in (1..order.len()).rev() {
            let j = shuffle.random_range(0..=i as u64) as usize;
            order.swap(i, j);
        }
        let mut total = 0.0;
        let mut steps = 0usize;
        for idx in order.chunks(batch) {
            let (views, labels) = train.views(idx);
            let augmented = augment
                .as_ref()
                .map(|a| a.frames(&views, run.seed, step * batch as u64));
            let views: Vec<&[u8]> = match &augmented {
                Some(frames) => frames.iter().map(|f| &f[..]).collect(),
                None => views,
            };
            let mut rng = episode_rng(run.seed, "supervised-step", step);
            total +=
                net.cross_entropy_step(&views, &labels, opt, run.max_grad_norm, &mut rng)? as f64;
            steps += 1;
            step += 1;
        }
        let (val_accuracy, val_loss) = val.score(net)?;
        let row = Epoch {
            epoch: e + 1,
            train_loss: total / steps.max(1) as f64,
            val_accuracy,
            val_loss,
        };
        on_epoch(&row, net)?;
        epochs.push(row);
        if val_accuracy > best_accuracy {
            best_accuracy = val_accuracy;
            best.copy_from(net)?;
            since_best = 0;
        } else {
            since_best += 1;
            if since_best >= run.patience {
                break;
            }
        }
    }
    Ok(epochs)
}

/// The supervised baseline's training run, as the train stage sets it up: cross-entropy on the
/// render stage's train-split labels, at most `episodes` epochs, early-stopped on the val
/// split; the best epoch's weights are the model.
pub(crate) struct Trainer<'a> {
    pub cfg: &'a TrainConfig,
    /// Side of the frames, pixels, and the number of actions.
    pub resolution: u32,
    pub actions: usize,
    pub train: LabelledFrames,
    pub val: LabelledFrames,
    /// The DQN's evaluation sets: the train split's is scored after each epoch, so the logs of
    /// both learners use the same frames.
    pub eval_sets: &'a [EvalSet],
    /// The training seed (`Pipeline::training_seed`): initialisation, exploration,
    /// mini-batches and dropout; the scenes come from the pipeline seed.
    pub seed: u64,
}

/// What a finished supervised run leaves for the stage to write.
pub(crate) struct Trained {
    /// The best epoch's weights.
    pub model: QNet,
    pub log: TrainingLog,
    /// Epochs run (the stage's rows).
    pub epochs: u64,
    /// The precision the network ran in (`auto` resolved).
    pub precision: Precision,
}

impl Trainer<'_> {
    /// Runs the whole training, noting progress through `hooks`.
    pub(crate) fn run(&self, hooks: &impl TrainingHooks) -> Result<Trained> {
        let cfg = self.cfg;
        let net_cfg = NetConfig::for_stage(cfg, self.resolution, self.actions);
        let precision = net_cfg.precision;
        hooks.note(&format!("network precision {}", precision.name()));
        hooks.note(&format!(
            "{} train frames, {} val frames (oracle labels)",
            self.train.frames.len(),
            self.val.frames.len()
        ));
        let init = derive_seed(self.seed, "net-init", 0);
        let mut net = QNet::new(net_cfg.clone(), init)?;
        let mut best = QNet::new(net_cfg, init)?;
        let mut opt = net.adam(AdamConfig {
            lr: cfg.learning_rate,
            ..AdamConfig::default()
        })?;
        let run = SupervisedRun {
            max_epochs: cfg.episodes,
            patience: cfg.early_stopping_patience.unwrap_or(3),
            batch_size: cfg.batch_size,
            max_grad_norm: Some(cfg.max_grad_norm),
            seed: derive_seed(self.seed, "supervised", 0),
            augment: cfg.augment,
        };
        let train_eval = self.eval_sets.iter().find(|s| s.split == Split::Train);
        let mut log = TrainingLog::default();
        let _reuse = crate::memory::ReuseLargeBlocks::start();
        let epochs = train(
            &mut net,
            &mut best,
            &mut opt,
            &self.train,
            &self.val,
            run,
            &mut |e, net| {
                hooks.advance(1);
                log_epoch(&mut log, train_eval, e, net)?;
                hooks.note(&format!(
                    "epoch {}: train cross-entropy {:.4}, val accuracy {:.1}%, val cross-entropy {:.4}",
                    e.epoch,
                    e.train_loss,
                    100.0 * e.val_accuracy,
                    e.val_loss
                ));
                Ok(())
            },
        )?;
        let kept = epochs.iter().fold(None::<&Epoch>, |b, e| match b {
            Some(b) if b.val_accuracy >= e.val_accuracy => Some(b),
            _ => Some(e),
        });
        if let Some(b) = kept {
            hooks.note(&format!(
                "kept epoch {} of {} (val accuracy {:.1}%)",
                b.epoch,
                epochs.len(),
                100.0 * b.val_accuracy
            ));
        }
        Ok(Trained {
            model: best,
            log,
            epochs: epochs.len() as u64,
            precision,
        })
    }
}

/// Logs epoch `e`: the train evaluation set's accuracy and cross-entropy (the frames the DQN's
/// log uses) and the val split's.
fn log_epoch(
    log: &mut TrainingLog,
    train_eval: Option<&EvalSet>,
    e: &Epoch,
    net: &QNet,
) -> Result<()> {
    if let Some(set) = train_eval {
        let sub = LabelledFrames {
            frames: set.frames.clone(),
            labels: set.oracle.clone(),
        };
        let (accuracy, loss) = sub.score(net)?;
        log.evals.push(EvalRow {
            episode: e.epoch - 1,
            split: Split::Train,
            accuracy_vs_oracle: accuracy,
            loss: Some(loss),
        });
    }
    log.evals.push(EvalRow {
        episode: e.epoch - 1,
        split: Split::Val,
        accuracy_vs_oracle: e.val_accuracy,
        loss: Some(e.val_loss),
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::{AdamConfig, NetConfig};
    use std::sync::Arc;

    /// Two classes a tiny network tells apart from the frame's brightness; early stopping keeps
    /// the best epoch's weights, which score what the best epoch reported.
    #[test]
    fn learns_a_separable_labelling_and_keeps_the_best_epoch() {
        let cfg = NetConfig {
            resolution: 16,
            channels: [2, 3, 4],
            dense: [8, 8],
            actions: 2,
            dropout: 0.0,
            precision: crate::nn::Precision::Fp32,
            dueling: false,
            previous_action: false,
        };
        let set = |n: usize, offset: u64| {
            let mut rng = episode_rng(9, "supervised-test", offset);
            let mut out = LabelledFrames::default();
            for i in 0..n {
                let label = i % 2;
                let base = if label == 0 { 40 } else { 200 };
                let f: Vec<u8> = (0..cfg.frame_len())
                    .map(|_| (base + rng.random_range(0..40u64)) as u8)
                    .collect();
                out.frames.push(Arc::from(f));
                out.labels.push(label);
            }
            out
        };
        let (tr, va) = (set(64, 0), set(32, 1));
        let mut net = QNet::new(cfg.clone(), 1).unwrap();
        let mut best = QNet::new(cfg, 2).unwrap();
        let mut opt = net
            .adam(AdamConfig {
                lr: 3e-3,
                ..AdamConfig::default()
            })
            .unwrap();
        let run = SupervisedRun {
            max_epochs: 30,
            patience: 30,
            batch_size: 16,
            max_grad_norm: None,
            seed: 5,
            augment: None,
        };
        let epochs = train(&mut net, &mut best, &mut opt, &tr, &va, run, &mut |_, _| {
            Ok(())
        })
        .unwrap();
        let top = epochs
            .iter()
            .map(|e| e.val_accuracy)
            .fold(f64::NEG_INFINITY, f64::max);
        assert!(top >= 0.95, "best val accuracy {top}");
        let (acc, _) = va.score(&best).unwrap();
        assert_eq!(acc, top);
        assert!(epochs.last().unwrap().train_loss < epochs[0].train_loss);
    }
}
