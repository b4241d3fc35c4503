//! The DQN learner (paper Algorithm 1): acting epsilon-greedily in the live scene, the replay
//! buffer, gradient steps on the online network against the target network, target updates,
//! and the periodic greedy evaluation on labelled frames. Everything that decides what the
//! network learns is here; the train stage around it reads the inputs and writes the files.
//!
//! Rounds: the episodes of a round are played in parallel with the same frozen online network
//! ([`Dqn::play`]); their transitions then enter the replay buffer in episode order and the
//! learner takes its gradient steps ([`Dqn::learn`]). Every random draw comes from the seed and
//! a counter (exploration from the episode index, mini-batches and dropout masks from the
//! gradient-step index), so the result depends on the seed and the thread count (floating-point
//! summation order in the kernels), never on thread timing.
//!
//! Reward shaping (the lost-marker penalty) is applied in one place, [`Shaping::apply`], to
//! online and offline transitions alike.
//!
//! The whole learning run around the learner (resuming, demonstrations, the rounds, the
//! evaluation and checkpoint cadence, the model choice) is [`Trainer`].

mod trainer;

pub(crate) use trainer::Trainer;

use super::augment::Augment;
use super::explore::{greedy, EpsilonSchedule};
use super::log::StepRow;
use super::n_step::n_step_returns;
use super::observation::observation;
use super::replay::{Frame, ReplayBuffer, Transition};
use super::run_state::{BestMark, BestWeights, Counters, Resumed};
use super::training_scene::TrainingScene;
use super::{AdamConfig, Batch, NetConfig, QNet, Result};
use crate::dataset::{FrameRecord, Split};
use crate::env::Environment;
use crate::nn::Adam;
use crate::pipeline::config::{LossKind, ModelSelection, TrainConfig};
use crate::render::decode_png;
use crate::rng::{derive_seed, episode_rng, unit};
use rand::RngExt;
use rayon::prelude::*;
use std::sync::Arc;

/// The lost-marker penalty: a transition that terminates (the marker left the field stop)
/// gets `penalty_mm` subtracted from its Eq. 8 reward, so losing the marker costs more than
/// any distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Shaping {
    pub penalty_mm: f64,
}

impl Shaping {
    /// The shaped reward of `t`, in place.
    pub(crate) fn apply(&self, t: &mut Transition) {
        if t.terminated {
            t.reward -= self.penalty_mm;
        }
    }
}

/// What one played episode produced.
pub(crate) struct Played {
    pub episode: u32,
    pub transitions: Vec<Transition>,
    pub steps: Vec<StepRow>,
    pub reward_sum: f64,
    /// Max Q of each greedy step.
    pub max_q: Vec<f64>,
    pub terminated: bool,
    pub truncated: bool,
}

/// What the learner did with one episode's transitions.
pub(crate) struct Learnt {
    /// Mean training loss of the gradient steps taken (None: none taken).
    pub mean_loss: Option<f64>,
    /// Mean of the greedy steps' max Q and the gradient steps' batch mean max Q.
    pub mean_max_q: Option<f64>,
}

/// Labelled frames for evaluation: whole episodes, spread over the split, at most `max` frames.
pub(crate) struct EvalSet {
    pub split: Split,
    pub frames: Vec<Frame>,
    pub oracle: Vec<usize>,
    /// Transitions within the selected episodes (for the TD loss).
    pub transitions: Vec<Transition>,
}

/// The rows (whole episodes, as ranges into `rows`) of an evaluation set of at most `max`
/// frames: every k-th episode, k chosen so that the episodes spread over the whole split. Pure,
/// on the states alone, so that only the chosen rows' images need be read.
pub(crate) fn eval_episodes<T>(
    rows: &[T],
    episode: impl Fn(&T) -> u32,
    max: usize,
) -> Vec<std::ops::Range<usize>> {
    let stride = rows.len().div_ceil(max.max(1)).max(1);
    let mut out = Vec::new();
    let mut kept = 0;
    for ep in crate::dataset::episode_ranges(rows, episode)
        .into_iter()
        .step_by(stride)
    {
        if kept + ep.len() > max && kept > 0 {
            break;
        }
        kept += ep.len();
        out.push(ep);
    }
    out
}

/// The evaluation set of every episode in `rows` (the rows [`eval_episodes`] picked), its
/// frames as a network that does (`previous_action`) or does not take the previous action
/// reads them.
pub(crate) fn eval_set(
    split: Split,
    rows: &[FrameRecord],
    previous_action: bool,
) -> std::result::Result<EvalSet, String> {
    let mut set = EvalSet {
        split,
        frames: Vec::new(),
        oracle: Vec::new(),
        transitions: Vec::new(),
    };
    for ep in crate::dataset::episodes(rows, |r| r.state.episode) {
        let frames: Vec<Frame> = ep
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let previous = super::observation::previous_action(ep, i);
                decode_png(&r.png).map(|rgb| Arc::from(observation(rgb, previous, previous_action)))
            })
            .collect::<std::result::Result<_, _>>()?;
        for (i, r) in ep.iter().enumerate() {
            if let (Some(a), Some(rew), Some(next)) =
                (r.state.action, r.state.reward, frames.get(i + 1))
            {
                set.transitions.push(Transition {
                    state: frames[i].clone(),
                    action: a as usize,
                    reward: rew,
                    next_state: next.clone(),
                    terminated: r.state.terminated,
                    steps: 1,
                });
            }
            set.oracle.push(r.state.oracle_action as usize);
        }
        set.frames.extend(frames);
    }
    Ok(set)
}

/// Adam's learning rate for the round starting at `episode`: linear from `learning_rate` at
/// episode 0 to `learning_rate * learning_rate_final_fraction` at the last episode.
pub(crate) fn learning_rate(cfg: &TrainConfig, episode: u32) -> f64 {
    let t = if cfg.episodes > 1 {
        (episode as f64 / (cfg.episodes - 1) as f64).min(1.0)
    } else {
        0.0
    };
    cfg.learning_rate * (1.0 + t * (cfg.learning_rate_final_fraction - 1.0))
}

/// The online and target networks, the optimiser, the replay buffer and the counters.
pub(crate) struct Dqn<'c> {
    pub online: QNet,
    pub target: QNet,
    pub opt: Adam,
    pub replay: ReplayBuffer,
    pub counters: Counters,
    cfg: &'c TrainConfig,
    seed: u64,
    loss: LossKind,
    shaping: Shaping,
    /// DQfD's demonstrations with the demonstrator's action (empty: none), kept apart from
    /// the replay ring so that they are never evicted.
    demos: Vec<(Transition, usize)>,
    /// `model_selection: best_val`: the online network at its best val evaluation so far.
    pub best: Option<BestWeights>,
}

impl<'c> Dqn<'c> {
    /// A fresh learner: both networks from the same seeded initialisation, an empty buffer.
    pub(crate) fn new(
        net: NetConfig,
        cfg: &'c TrainConfig,
        shaping: Shaping,
        seed: u64,
        resolution: u32,
    ) -> Result<Self> {
        let online = QNet::new(net.clone(), derive_seed(seed, "net-init", 0))?;
        let mut target = QNet::new(net, derive_seed(seed, "net-init", 0))?;
        target.copy_from(&online)?;
        let opt = online.adam(AdamConfig {
            lr: cfg.learning_rate,
            ..AdamConfig::default()
        })?;
        let previous_action = online.config().previous_action;
        let replay =
            ReplayBuffer::with_previous_action(cfg.buffer_size, resolution, previous_action)?;
        let counters = Counters {
            episodes_done: 0,
            env_steps: 0,
            grad_steps: 0,
        };
        Ok(Self::assemble(
            online, target, opt, replay, counters, cfg, shaping, seed,
        ))
    }

    /// The learner a checkpoint saved, to continue exactly where it stopped.
    pub(crate) fn resume(r: Resumed, cfg: &'c TrainConfig, shaping: Shaping, seed: u64) -> Self {
        let mut dqn = Self::assemble(
            r.online, r.target, r.opt, r.replay, r.counters, cfg, shaping, seed,
        );
        dqn.best = r.best;
        dqn
    }

    #[allow(clippy::too_many_arguments)]
    fn assemble(
        online: QNet,
        target: QNet,
        opt: Adam,
        replay: ReplayBuffer,
        counters: Counters,
        cfg: &'c TrainConfig,
        shaping: Shaping,
        seed: u64,
    ) -> Self {
        let loss = cfg.loss;
        Dqn {
            online,
            target,
            opt,
            replay,
            counters,
            cfg,
            seed,
            loss,
            shaping,
            demos: Vec::new(),
            best: None,
        }
    }

    /// Seeds the replay buffer with a dataset's recorded transitions (demonstrations), shaped
    /// like online ones.
    pub(crate) fn seed_from_frames(&mut self, rows: &[FrameRecord]) -> Result<usize> {
        let rule = self.batch_rule();
        Ok(self
            .replay
            .extend_from_frames(rows, &|ts| rule.returns(ts))?)
    }

    /// Loads DQfD's demonstrations (the render stage's train split), shaped like online
    /// transitions; without a `demonstrations` block this does nothing. Not checkpointed: a
    /// resumed run loads the same rows again.
    pub(crate) fn load_demonstrations(&mut self, rows: &[FrameRecord]) -> Result<usize> {
        if self.cfg.demonstrations.is_none() {
            return Ok(0);
        }
        let rule = self.batch_rule();
        self.demos = self
            .replay
            .demonstrations_from_frames(rows, &|ts| rule.returns(ts))?;
        Ok(self.demos.len())
    }

    /// DQfD's pre-training phase: `pretrain_steps` gradient steps on the demonstrations
    /// alone, once, before the first episode (a resumed run has done them), calling `done`
    /// with the count after each. Returns the mean TD and margin losses, `None` when no step
    /// was taken.
    pub(crate) fn pretrain(
        &mut self,
        done: &dyn Fn(u64, u64),
    ) -> Result<Option<(f64, Option<f64>)>> {
        let steps = self
            .cfg
            .demonstrations
            .as_ref()
            .map_or(0, |d| d.pretrain_steps);
        if steps == 0 || self.demos.is_empty() || self.counters.grad_steps > 0 {
            return Ok(None);
        }
        let (mut td, mut margin, mut with_margin) = (0.0, 0.0, 0usize);
        for k in 0..steps {
            let stats = self.gradient_step()?;
            done(k + 1, steps);
            td += stats.loss as f64;
            if let Some(m) = stats.margin_loss {
                margin += m as f64;
                with_margin += 1;
            }
        }
        let n = steps as f64;
        Ok(Some((
            td / n,
            (with_margin > 0).then(|| margin / with_margin as f64),
        )))
    }

    /// One gradient step on a fresh mini-batch (its draws from the gradient-step counter), and
    /// the target update it may be due.
    fn gradient_step(&mut self) -> Result<super::net::StepStats> {
        let cfg = self.cfg;
        let mut rng = episode_rng(self.seed, "learner", self.counters.grad_steps);
        let demo_cfg = cfg.demonstrations.as_ref();
        let from_demos = match demo_cfg {
            _ if self.demos.is_empty() => 0,
            Some(_) if self.replay.is_empty() => cfg.batch_size,
            Some(d) => ((d.share * cfg.batch_size as f64).round() as usize).min(cfg.batch_size),
            None => 0,
        };
        let mut sample = if from_demos < cfg.batch_size {
            self.replay.sample(cfg.batch_size - from_demos, &mut rng)?
        } else {
            Vec::new()
        };
        let mut expert = vec![None; sample.len()];
        for _ in 0..from_demos {
            let (t, e) = &self.demos[rng.random_range(0..self.demos.len() as u64) as usize];
            sample.push(t);
            expert.push(Some(*e));
        }
        let mut batch = self.batch_rule().batch(&sample);
        // `train.augment`: each state and next state its own draw, from this step's streams.
        let augment = cfg
            .augment
            .as_ref()
            .and_then(|a| Augment::new(a, self.online.config().resolution));
        let augmented = augment.map(|a| {
            let first = self.counters.grad_steps * 2 * batch.states.len() as u64;
            let n = batch.states.len() as u64;
            (
                a.frames(&batch.states, self.seed, first),
                a.frames(&batch.next_states, self.seed, first + n),
            )
        });
        if let Some((states, next_states)) = &augmented {
            batch.states = states.iter().map(|f| &f[..]).collect();
            batch.next_states = next_states.iter().map(|f| &f[..]).collect();
        }
        if let Some(d) = demo_cfg.filter(|_| from_demos > 0) {
            batch.expert = expert;
            batch.margin = Some(super::net::MarginLoss {
                margin: d.margin_mm as f32,
                weight: d.weight as f32,
            });
        }
        let stats = self
            .online
            .train_step(&self.target, &batch, &mut self.opt, &mut rng)?;
        self.counters.grad_steps += 1;
        if self
            .counters
            .grad_steps
            .is_multiple_of(cfg.target_update_every)
        {
            if cfg.tau >= 1.0 {
                self.target.copy_from(&self.online)?;
            } else {
                self.target.soft_update(&self.online, cfg.tau)?;
            }
        }
        Ok(stats)
    }

    /// Counts the `episodes` of the round just learnt from as done.
    pub(crate) fn end_round(&mut self, episodes: u32) {
        self.counters.episodes_done += episodes;
    }

    /// Sets the learning rate of the round that starts now.
    pub(crate) fn start_round(&mut self) -> Result<()> {
        let lr = learning_rate(self.cfg, self.counters.episodes_done);
        Ok(self.opt.set_lr(lr)?)
    }

    /// Plays the episodes of one round in parallel with the frozen online network; each
    /// episode's epsilon count starts at the round's first step. `done` is called as each
    /// episode ends. Results are in `episodes` order.
    pub(crate) fn play(
        &self,
        scene: TrainingScene<'_>,
        schedule: &EpsilonSchedule,
        episodes: &[u32],
        done: &(dyn Fn() + Sync),
    ) -> Vec<Result<Played>> {
        let step0 = self.counters.env_steps;
        episodes
            .par_iter()
            .map(|&e| {
                let p = play(&self.online, scene, self.seed, e, e, schedule, step0);
                done();
                p
            })
            .collect()
    }

    /// Puts an episode's transitions into the replay buffer, shaped, in order, taking a
    /// gradient step every `train_every` environment steps once `learning_starts` are done,
    /// and updating the target network every `target_update_every` gradient steps.
    pub(crate) fn learn(&mut self, played: Played) -> Result<Learnt> {
        let cfg = self.cfg;
        let mut losses = Vec::new();
        let mut qs = played.max_q;
        for t in self.batch_rule().returns(played.transitions) {
            self.replay.push(t)?;
            self.counters.env_steps += 1;
            let steps = self.counters.env_steps;
            if steps >= cfg.learning_starts && steps.is_multiple_of(cfg.train_every) {
                let stats = self.gradient_step()?;
                losses.push(stats.loss as f64);
                qs.push(stats.mean_max_q as f64);
            }
        }
        let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
        Ok(Learnt {
            mean_loss: mean(&losses),
            mean_max_q: mean(&qs),
        })
    }

    /// Greedy accuracy against the oracle label, and the TD loss on the set's transitions with
    /// the online and target networks in eval mode: the training loss exactly (the same reward
    /// shaping, Double DQN rule, Huber or MSE, through [`QNet::td_loss`]), so the logged train
    /// and val losses (Figs 8 and 9) are the loss being minimised.
    pub(crate) fn evaluate(&self, set: &EvalSet) -> Result<(f64, Option<f64>)> {
        evaluate(&self.online, &self.target, set, &self.batch_rule())
    }

    /// Offers the val accuracy of the evaluation after `episodes_done` episodes to model
    /// selection: with `best_val`, a strictly better one copies the online network. Returns
    /// whether it did.
    pub(crate) fn offer_val_accuracy(&mut self, episodes_done: u32, accuracy: f64) -> Result<bool> {
        if self.cfg.model_selection != ModelSelection::BestVal
            || self
                .best
                .as_ref()
                .is_some_and(|b| b.mark.val_accuracy >= accuracy)
        {
            return Ok(false);
        }
        let mark = BestMark {
            episodes_done,
            val_accuracy: accuracy,
        };
        match &mut self.best {
            Some(b) => {
                b.net.copy_from(&self.online)?;
                b.mark = mark;
            }
            None => {
                self.best = Some(BestWeights {
                    mark,
                    net: self.online.duplicate()?,
                })
            }
        }
        Ok(true)
    }

    /// The weights that become the stage's model: the best val evaluation's under
    /// `model_selection: best_val` (the online network if none was evaluated), else the online
    /// network.
    pub(crate) fn model(&self) -> (&QNet, Option<BestMark>) {
        match &self.best {
            Some(b) => (&b.net, Some(b.mark)),
            None => (&self.online, None),
        }
    }

    /// How a mini-batch is scored: discount, loss, Double DQN, clipping and shaping, as trained.
    fn batch_rule(&self) -> BatchRule {
        BatchRule {
            gamma: self.cfg.gamma as f32,
            loss: self.loss,
            double_dqn: self.cfg.double_dqn,
            advantage_learning: self.cfg.advantage_learning as f32,
            max_grad_norm: Some(self.cfg.max_grad_norm),
            shaping: self.shaping,
            n_step: self.cfg.n_step,
        }
    }
}

/// Everything about a mini-batch's loss that is not the transitions themselves: one value
/// for the learner's gradient steps and for the logged evaluation loss.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BatchRule {
    pub gamma: f32,
    pub loss: LossKind,
    pub double_dqn: bool,
    pub advantage_learning: f32,
    pub max_grad_norm: Option<f64>,
    pub shaping: Shaping,
    /// n-step returns (`agent::n_step`; 1: one-step).
    pub n_step: u32,
}

impl BatchRule {
    /// The transitions a learner stores for one-step transitions `ts` played or recorded in
    /// order: each shaped, then turned into n-step ones (unchanged for `n_step` 1).
    pub(crate) fn returns(&self, mut ts: Vec<Transition>) -> Vec<Transition> {
        for t in &mut ts {
            self.shaping.apply(t);
        }
        if self.n_step <= 1 {
            return ts;
        }
        n_step_returns(&ts, self.n_step, self.gamma as f64)
    }

    /// The batch of `ts`, whose rewards are already shaped (replay-buffer transitions).
    pub(crate) fn batch<'a>(&self, ts: &[&'a Transition]) -> Batch<'a> {
        Batch {
            states: ts.iter().map(|t| &t.state[..]).collect(),
            actions: ts.iter().map(|t| t.action).collect(),
            rewards: ts.iter().map(|t| t.reward as f32).collect(),
            next_states: ts.iter().map(|t| &t.next_state[..]).collect(),
            dones: ts.iter().map(|t| t.terminated).collect(),
            steps: ts.iter().map(|t| t.steps).collect(),
            gamma: self.gamma,
            loss: self.loss,
            double_dqn: self.double_dqn,
            advantage_learning: self.advantage_learning,
            max_grad_norm: self.max_grad_norm,
            expert: Vec::new(),
            margin: None,
        }
    }
}

/// See [`Dqn::evaluate`]. The set's transitions carry the datasets' plain Eq. 8 reward; they
/// are shaped (and made n-step) here as replay transitions are.
pub(crate) fn evaluate(
    online: &QNet,
    target: &QNet,
    set: &EvalSet,
    rule: &BatchRule,
) -> Result<(f64, Option<f64>)> {
    let mut agree = 0usize;
    for (chunk, labels) in set.frames.chunks(64).zip(set.oracle.chunks(64)) {
        let views: Vec<&[u8]> = chunk.iter().map(|f| &f[..]).collect();
        let q = online.q_values(&views)?;
        agree += q
            .iter()
            .zip(labels)
            .filter(|(q, l)| greedy(q) == **l)
            .count();
    }
    let accuracy = agree as f64 / set.frames.len().max(1) as f64;
    if set.transitions.is_empty() {
        return Ok((accuracy, None));
    }
    let mut total = 0.0;
    let stored = rule.returns(set.transitions.clone());
    for chunk in stored.chunks(64) {
        let refs: Vec<&Transition> = chunk.iter().collect();
        total += online.td_loss(target, &rule.batch(&refs))? * chunk.len() as f64;
    }
    Ok((accuracy, Some(total / set.transitions.len() as f64)))
}

/// Plays one training episode with the frozen `net`, epsilon-greedy from `schedule` starting at
/// global step `step0`. The network is only run on greedy steps.
fn play(
    net: &QNet,
    scene: TrainingScene<'_>,
    explore_seed: u64,
    episode: u32,
    index_in_run: u32,
    schedule: &EpsilonSchedule,
    step0: u64,
) -> Result<Played> {
    let mut env = Environment::new(scene.sim, scene.ren, scene.scene_seed);
    let n_actions = env.actions().len();
    let mut rng = episode_rng(explore_seed, "train-explore", episode as u64);
    let with_previous = net.config().previous_action;
    let first = env.reset(episode, Split::Train).rgb;
    let mut frame: Frame = Arc::from(observation(first, None, with_previous));
    let half = scene.ren.resolution as f64 / 2.0;
    let mut out = Played {
        episode,
        transitions: Vec::new(),
        steps: Vec::new(),
        reward_sum: 0.0,
        max_q: Vec::new(),
        terminated: false,
        truncated: false,
    };
    let mut t = 0u64;
    loop {
        let eps = schedule.epsilon(step0 + t, index_in_run);
        let random = unit(&mut rng) < eps;
        let action = if random {
            rng.random_range(0..n_actions as u64) as usize
        } else {
            let q = net.q_values(&[&frame[..]])?.remove(0);
            out.max_q
                .push(q.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as f64);
            greedy(&q)
        };
        let seen = env.observed().cloned();
        let s = env.step(action);
        if let Some(o) = seen {
            out.steps.push(StepRow {
                episode,
                step: t as u32,
                offset_x_mm: o.marker_offset_mm[0],
                offset_y_mm: o.marker_offset_mm[1],
                offset_u_px: o.pixels.ellipse_u_px - half,
                offset_v_px: o.pixels.ellipse_v_px - half,
                marker_visible: o.state.marker_visible,
                action: action as u8,
                random,
                oracle: o.state.oracle_action,
                reward: s.reward,
                epsilon: eps,
            });
        }
        let next: Frame = Arc::from(observation(s.observation.rgb, Some(action), with_previous));
        out.reward_sum += s.reward;
        out.transitions.push(Transition {
            state: frame,
            action,
            reward: s.reward,
            next_state: next.clone(),
            terminated: s.terminated,
            steps: 1,
        });
        frame = next;
        t += 1;
        if s.terminated || s.truncated {
            out.terminated = s.terminated;
            out.truncated = s.truncated;
            return Ok(out);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    #[allow(clippy::single_range_in_vec_init)] // lists of row ranges, some of one range
    fn eval_episodes_are_whole_spread_and_within_the_frame_budget() {
        // 10 episodes of 5 rows (episode ids as rows).
        let rows: Vec<u32> = (0..10).flat_map(|e| [e; 5]).collect();
        let picked = |max| eval_episodes(&rows, |r| *r, max);
        // 50 rows, at most 12: every 5th episode, both within the budget.
        assert_eq!(picked(12), [0..5, 25..30]);
        // A budget above the split keeps every episode.
        assert_eq!(picked(100).len(), 10);
        // The first episode is kept even when it alone exceeds the budget.
        assert_eq!(picked(3), [0..5]);
        assert!(eval_episodes(&[] as &[u32], |r| *r, 8).is_empty());
    }

    #[test]
    fn shaping_penalises_only_terminating_transitions() {
        let f: Frame = Arc::from(vec![0u8; 3]);
        let t = |terminated| Transition {
            state: f.clone(),
            action: 0,
            reward: -0.5,
            next_state: f.clone(),
            terminated,
            steps: 1,
        };
        let s = Shaping { penalty_mm: 10.0 };
        let (mut a, mut b) = (t(true), t(false));
        s.apply(&mut a);
        s.apply(&mut b);
        assert_eq!((a.reward, b.reward), (-10.5, -0.5));
    }

    /// `best_val` keeps the online weights of the strictly best val evaluation (the earliest on
    /// a tie) and `model()` returns them; `last` keeps nothing and returns the online network.
    #[test]
    fn best_val_keeps_the_weights_of_the_best_evaluation() {
        let mut cfg: TrainConfig = serde_json::from_value(serde_json::json!({
            "inputs": ["simulate", "render"],
            "episodes": 4,
            "model_selection": "best_val",
        }))
        .unwrap();
        let net = NetConfig {
            resolution: 16,
            channels: [2, 2, 2],
            dense: [4, 4],
            actions: 4,
            dropout: 0.0,
            precision: crate::nn::Precision::Fp32,
            dueling: false,
            previous_action: false,
        };
        let weights = |n: &QNet| -> Vec<f32> {
            n.parameters()[0]
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        let shaping = Shaping { penalty_mm: 10.0 };
        let other = QNet::new(net.clone(), 9).unwrap();
        {
            let mut dqn = Dqn::new(net.clone(), &cfg, shaping, 1, 16).unwrap();
            let first = weights(&dqn.online);
            assert!(dqn.offer_val_accuracy(2, 0.5).unwrap());
            dqn.online.copy_from(&other).unwrap();
            // Not better (a tie, then worse): the first weights stay.
            assert!(!dqn.offer_val_accuracy(4, 0.5).unwrap());
            assert!(!dqn.offer_val_accuracy(6, 0.25).unwrap());
            let (model, mark) = dqn.model();
            assert_eq!(weights(model), first);
            assert_eq!(
                mark,
                Some(BestMark {
                    episodes_done: 2,
                    val_accuracy: 0.5
                })
            );
            // Better: the current weights are copied, not shared.
            assert!(dqn.offer_val_accuracy(8, 0.75).unwrap());
            dqn.online
                .copy_from(&QNet::new(net.clone(), 5).unwrap())
                .unwrap();
            assert_eq!(weights(dqn.model().0), weights(&other));
        }
        cfg.model_selection = ModelSelection::Last;
        let mut dqn = Dqn::new(net, &cfg, shaping, 1, 16).unwrap();
        assert!(!dqn.offer_val_accuracy(2, 0.9).unwrap());
        let (model, mark) = dqn.model();
        assert!(mark.is_none());
        assert_eq!(weights(model), weights(&dqn.online));
    }

    /// The logged loss is the training loss: the eval-set TD loss equals the loss the training
    /// step reports on the same transitions (dropout off, so both forwards agree), with the
    /// lost-marker penalty and Double DQN in both. Plain Eq. 8 and a plain max (the old logged
    /// loss) differ by the penalty on the terminated transition.
    #[test]
    fn the_logged_td_loss_is_the_training_loss() {
        let cfg = NetConfig {
            resolution: 16,
            channels: [2, 3, 4],
            dense: [5, 4],
            actions: 4,
            dropout: 0.0,
            precision: crate::nn::Precision::Fp32,
            dueling: false,
            previous_action: false,
        };
        let online = QNet::new(cfg.clone(), 1).unwrap();
        let target = QNet::new(cfg.clone(), 2).unwrap();
        let frame = |k: u8| -> Frame {
            Arc::from(
                (0..cfg.frame_len())
                    .map(|i| (i as u8).wrapping_mul(k))
                    .collect::<Vec<u8>>(),
            )
        };
        // One episode over shared frames, so n-step returns chain through it.
        let frames: Vec<Frame> = (1..=7u8).map(frame).collect();
        let transitions: Vec<Transition> = (0..6usize)
            .map(|k| Transition {
                state: frames[k].clone(),
                action: k % 4,
                reward: -0.1 * k as f64,
                next_state: frames[k + 1].clone(),
                terminated: k == 5,
                steps: 1,
            })
            .collect();
        let set = EvalSet {
            split: Split::Val,
            frames: transitions.iter().map(|t| t.state.clone()).collect(),
            oracle: vec![0; transitions.len()],
            transitions: transitions.clone(),
        };
        let mut logged_by_n = Vec::new();
        for n_step in [1, 3] {
            let rule = BatchRule {
                gamma: 0.9,
                loss: LossKind::Huber,
                double_dqn: true,
                advantage_learning: 0.0,
                max_grad_norm: None,
                shaping: Shaping { penalty_mm: 10.0 },
                n_step,
            };
            let (_, logged) = evaluate(&online, &target, &set, &rule).unwrap();
            let stored = rule.returns(transitions.clone());
            assert_eq!(stored[0].steps, n_step);
            let refs: Vec<&Transition> = stored.iter().collect();
            let mut trial = QNet::new(cfg.clone(), 1).unwrap();
            trial.copy_from(&online).unwrap();
            let mut opt = trial.adam(AdamConfig::default()).unwrap();
            let mut rng = episode_rng(3, "test", 0);
            let trained = trial
                .train_step(&target, &rule.batch(&refs), &mut opt, &mut rng)
                .unwrap()
                .loss as f64;
            let logged = logged.unwrap();
            assert!(
                (logged - trained).abs() <= 1e-5 * trained.abs().max(1.0),
                "n_step {n_step}: logged {logged} vs training {trained}"
            );
            logged_by_n.push(logged);
        }
        assert_ne!(logged_by_n[0], logged_by_n[1]);
    }
}
