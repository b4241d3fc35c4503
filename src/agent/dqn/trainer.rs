//! The whole DQN learning run: resume from a checkpoint or start afresh (seeding the replay
//! buffer from the render stage's train split with `offline_pretrain`), load DQfD's
//! demonstrations and pre-train on them, then play rounds of episodes until `episodes` are
//! done, evaluating every `eval_every` episodes and checkpointing every `checkpoint_every`, and
//! choose the model (`model_selection`). The stage hands in its hooks (progress, the train
//! split on demand, the fault-injection point after a checkpoint) and writes what comes back.

use super::{Dqn, EvalSet, Played, Shaping};
use crate::agent::checkpoint::{Checkpoints, Found};
use crate::agent::explore::EpsilonSchedule;
use crate::agent::log::{EpisodeRow, EvalRow, TrainingLog};
use crate::agent::run_state::BestMark;
use crate::agent::training::{penalty_note, TrainError, TrainingHooks};
use crate::agent::training_scene::TrainingScene;
use crate::agent::{Adam, NetConfig, QNet};
use crate::dataset::{FrameRecord, Split};
use crate::nn::Precision;
use crate::pipeline::config::TrainConfig;
use crate::scene::ActionSet;
use std::cell::OnceCell;

/// A DQN training run, as the train stage sets it up.
pub(crate) struct Trainer<'a> {
    pub cfg: &'a TrainConfig,
    pub scene: TrainingScene<'a>,
    /// The periodic greedy evaluations' labelled frames (render's train and val splits).
    pub eval_sets: &'a [EvalSet],
    /// The training seed (`Pipeline::training_seed`): initialisation, exploration,
    /// mini-batches and dropout; the scenes come from the pipeline seed.
    pub seed: u64,
    /// The stage's checkpoints, and the key a checkpoint must carry to be resumed.
    pub checkpoints: &'a Checkpoints,
    pub resume_key: &'a str,
    /// Start over (`--force`): every checkpoint is removed, none resumed.
    pub start_over: bool,
    /// The pool a round's episodes are played on.
    pub pool: &'a rayon::ThreadPool,
}

/// What a finished run leaves for the stage to write.
pub(crate) struct Trained {
    /// The stage's model: the online network, or the best val evaluation's weights.
    pub model: QNet,
    /// Adam's state, saved with the model when the model is the online network.
    pub model_optimiser: Option<Adam>,
    pub target: QNet,
    pub log: TrainingLog,
    /// `model_selection: best_val`: when the model's weights were taken.
    pub selected: Option<BestMark>,
    /// Environment steps taken (the stage's rows).
    pub env_steps: u64,
    /// The precision the networks ran in (`auto` resolved).
    pub precision: Precision,
}

type Outcome<T, H> = Result<T, TrainError<<H as TrainingHooks>::Error>>;

/// The render stage's train split, asked of the hooks once and kept for offline seeding and
/// demonstrations alike.
struct TrainSplit<'h, H> {
    hooks: &'h H,
    rows: OnceCell<Vec<FrameRecord>>,
}

impl<H: TrainingHooks> TrainSplit<'_, H> {
    fn rows(&self) -> Outcome<&[FrameRecord], H> {
        if let Some(rows) = self.rows.get() {
            return Ok(rows);
        }
        let rows = self.hooks.train_frames().map_err(TrainError::Hook)?;
        Ok(self.rows.get_or_init(|| rows))
    }
}

impl<'a> Trainer<'a> {
    /// Runs the whole training, noting progress through `hooks`.
    pub(crate) fn run<H: TrainingHooks>(&self, hooks: &H) -> Outcome<Trained, H> {
        let cfg = self.cfg;
        let actions = ActionSet::from_config(&self.scene.sim.microscope).len();
        let net_cfg = NetConfig::for_stage(cfg, self.scene.ren.resolution, actions);
        let precision = net_cfg.precision;
        let auto = if cfg.network.precision.is_auto() {
            " (auto)"
        } else {
            ""
        };
        hooks.note(&format!("network precision {}{auto}", precision.name()));
        hooks.note(&penalty_note(cfg, self.scene.sim));
        let split = TrainSplit {
            hooks,
            rows: OnceCell::new(),
        };
        let (mut dqn, mut log) = self.start(net_cfg, hooks, &split)?;
        let demonstrations = match cfg.demonstrations {
            Some(_) => Some(dqn.load_demonstrations(split.rows()?)?),
            None => None,
        };
        // From here on, data is read only for checkpoints: the gradient steps (pre-training and
        // online) ask for the same large blocks step after step (`memory::HugePageAlloc`).
        let _reuse = crate::memory::ReuseLargeBlocks::start();
        if let Some(n) = demonstrations {
            pretrain(&mut dqn, n, hooks)?;
        }
        let schedule = EpsilonSchedule::of_stage(cfg, self.scene.sim)?;
        while dqn.counters.episodes_done < cfg.episodes {
            self.round(&mut dqn, &schedule, &mut log, hooks)?;
        }
        Ok(finish(dqn, log, precision, hooks))
    }

    /// The learner and log to continue from: the newest checkpoint made for this run's key, or
    /// a fresh learner (a stale checkpoint is noted and removed).
    fn start<H: TrainingHooks>(
        &self,
        net_cfg: NetConfig,
        hooks: &H,
        split: &TrainSplit<'_, H>,
    ) -> Outcome<(Dqn<'a>, TrainingLog), H> {
        let cfg = self.cfg;
        let resolution = self.scene.ren.resolution;
        let shaping = Shaping {
            penalty_mm: cfg.lost_marker_penalty_mm(self.scene.sim),
        };
        if self.start_over {
            self.checkpoints.clear()?;
        }
        let found = self.checkpoints.find(
            self.resume_key,
            &net_cfg,
            cfg.buffer_size,
            resolution,
            &|m| hooks.note(m),
        )?;
        if let Found::Resumable(mut r) = found {
            hooks.note(&format!(
                "resuming from {} ({} of {} episodes done)",
                r.folder.display(),
                r.counters.episodes_done,
                cfg.episodes
            ));
            hooks.advance(r.counters.episodes_done as u64);
            let log = std::mem::take(&mut r.log);
            return Ok((Dqn::resume(*r, cfg, shaping, self.seed), log));
        }
        if let Found::Stale { folder } = found {
            hooks.note(&format!(
                "not resuming from {}: it was made for another configuration",
                folder.display()
            ));
            self.checkpoints.clear()?;
        }
        let mut dqn = Dqn::new(net_cfg, cfg, shaping, self.seed, resolution)?;
        if cfg.offline_pretrain {
            dqn.seed_from_frames(split.rows()?)?;
        }
        Ok((dqn, TrainingLog::default()))
    }

    /// One round: its episodes played in parallel, learnt from in order, evaluated when due;
    /// then a checkpoint when one is due and the run is not finished.
    fn round<H: TrainingHooks>(
        &self,
        dqn: &mut Dqn<'a>,
        schedule: &EpsilonSchedule,
        log: &mut TrainingLog,
        hooks: &H,
    ) -> Outcome<(), H> {
        let cfg = self.cfg;
        let before = dqn.counters.episodes_done;
        let round: Vec<u32> =
            (before..(before + cfg.episodes_per_round).min(cfg.episodes)).collect();
        dqn.start_round()?;
        let step0 = dqn.counters.env_steps;
        let learner = &*dqn;
        let played = self
            .pool
            .install(|| learner.play(self.scene, schedule, &round, &|| hooks.advance(1)));
        for p in played {
            let p = p?;
            let epsilon = schedule.epsilon(step0, p.episode);
            self.learn_episode(dqn, p, epsilon, log, hooks)?;
        }
        dqn.end_round(round.len() as u32);
        let episode = dqn.counters.episodes_done;
        if episode < cfg.episodes && episode / cfg.checkpoint_every > before / cfg.checkpoint_every
        {
            self.checkpoints.save(
                self.resume_key,
                dqn.counters,
                &dqn.online,
                &dqn.target,
                &dqn.opt,
                &dqn.replay,
                log,
                dqn.best.as_ref(),
            )?;
            hooks.checkpoint_written();
        }
        Ok(())
    }

    /// Learns from one played episode (its exploration rate `epsilon` as logged), logs it, and
    /// evaluates when it completes an `eval_every` (or the last) episode.
    fn learn_episode<H: TrainingHooks>(
        &self,
        dqn: &mut Dqn<'a>,
        mut p: Played,
        epsilon: f64,
        log: &mut TrainingLog,
        hooks: &H,
    ) -> Outcome<(), H> {
        let e = p.episode;
        log.steps.append(&mut p.steps);
        let (length, terminated, truncated, reward_sum) = (
            p.transitions.len() as u32,
            p.terminated,
            p.truncated,
            p.reward_sum,
        );
        let learnt = dqn.learn(p)?;
        log.episodes.push(EpisodeRow {
            episode: e,
            reward_sum,
            length,
            mean_loss: learnt.mean_loss,
            epsilon,
            mean_max_q: learnt.mean_max_q,
            terminated,
            truncated,
        });
        let done = e + 1;
        if done.is_multiple_of(self.cfg.eval_every) || done == self.cfg.episodes {
            self.evaluate(dqn, done, log, hooks)?;
        }
        Ok(())
    }

    /// The periodic evaluation after `done` episodes, on every set, offering the val accuracy
    /// to model selection.
    fn evaluate<H: TrainingHooks>(
        &self,
        dqn: &mut Dqn<'a>,
        done: u32,
        log: &mut TrainingLog,
        hooks: &H,
    ) -> Outcome<(), H> {
        for set in self.eval_sets {
            let (accuracy, l) = dqn.evaluate(set)?;
            hooks.note(&format!(
                "after {done} episodes: greedy agreement with the oracle on {} frames {:.1}%{}",
                set.split.name(),
                100.0 * accuracy,
                l.map_or_else(String::new, |l| format!(", TD loss {l:.4}"))
            ));
            log.evals.push(EvalRow {
                episode: done - 1,
                split: set.split,
                accuracy_vs_oracle: accuracy,
                loss: l,
            });
            if set.split == Split::Val && dqn.offer_val_accuracy(done, accuracy)? {
                hooks.note(
                    "the best val accuracy so far: kept as the model (model_selection: best_val)",
                );
            }
        }
        Ok(())
    }
}

/// DQfD's pre-training on the `demonstrations` loaded, with a line every 10% of its steps
/// (rate and ETA: it can take many minutes at 128 px before the first episode moves the bar).
fn pretrain<H: TrainingHooks>(
    dqn: &mut Dqn<'_>,
    demonstrations: usize,
    hooks: &H,
) -> Outcome<(), H> {
    hooks.note(&format!(
        "{demonstrations} demonstrations from the render stage's train split (DQfD margin loss)"
    ));
    let start = std::time::Instant::now();
    let report = |k: u64, of: u64| {
        if k.is_multiple_of((of / 10).max(1)) || k == of {
            let s = start.elapsed().as_secs_f64();
            let rate = k as f64 / s.max(1e-9);
            hooks.note(&format!(
                "pre-training on the demonstrations: {k}/{of} gradient steps ({rate:.2} steps/s, ETA {:.0} s)",
                (of - k) as f64 / rate.max(1e-9)
            ));
        }
    };
    if let Some((td, margin)) = dqn.pretrain(&report)? {
        hooks.note(&format!(
            "pre-trained on the demonstrations: {} gradient steps, mean TD loss {td:.4}{}",
            dqn.counters.grad_steps,
            margin.map_or_else(String::new, |m| format!(", margin loss {m:.4}"))
        ));
    }
    Ok(())
}

/// The model chosen (noted when it is the best val evaluation's) and the rest of the run.
fn finish<H: TrainingHooks>(
    dqn: Dqn<'_>,
    log: TrainingLog,
    precision: Precision,
    hooks: &H,
) -> Trained {
    let (_, selected) = dqn.model();
    if let Some(mark) = selected {
        hooks.note(&format!(
            "model: the weights after {} episodes (val accuracy {:.1}%, the best of the \
             periodic evaluations)",
            mark.episodes_done,
            100.0 * mark.val_accuracy
        ));
    }
    let Dqn {
        online,
        target,
        opt,
        best,
        counters,
        ..
    } = dqn;
    let (model, model_optimiser) = match best {
        Some(b) => (b.net, None),
        None => (online, Some(opt)),
    };
    Trained {
        model,
        model_optimiser,
        target,
        log,
        selected,
        env_steps: counters.env_steps,
        precision,
    }
}
