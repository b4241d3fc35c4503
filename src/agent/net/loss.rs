//! What the network learns from: the minibatch, the TD loss (Huber or MSE, on Double DQN's
//! and advantage learning's targets), DQfD's large-margin loss and behaviour cloning's
//! cross-entropy, and the update steps that minimise them.

use super::super::{AgentError, Result};
use super::{NetConfig, QNet};
use crate::nn::optim::Adam;
use crate::pipeline::config::LossKind;
use crate::pipeline::limits::GAMMA;
use candle_core::{DType, Device, Tensor};
use rand::Rng;

/// One minibatch of transitions. Frames are `resolution^2 * 3` RGB bytes; `dones` marks
/// terminated transitions only (a time-limit truncation must keep bootstrapping, so pass
/// `false` for it).
#[derive(Clone, Debug)]
pub(crate) struct Batch<'a> {
    pub states: Vec<&'a [u8]>,
    pub actions: Vec<usize>,
    pub rewards: Vec<f32>,
    pub next_states: Vec<&'a [u8]>,
    pub dones: Vec<bool>,
    /// Per transition, the rewards its reward sums (`Transition::steps`; 1 for one-step): the
    /// bootstrap is discounted by `gamma^steps`. Empty: all one-step.
    pub steps: Vec<u32>,
    /// Discount factor.
    pub gamma: f32,
    pub loss: LossKind,
    /// Double DQN: the online network picks the next action, the target network values it.
    pub double_dqn: bool,
    /// Advantage learning's `alpha` (0: plain Q-learning); see [`advantage_learning`].
    pub advantage_learning: f32,
    /// Rescale the whole gradient to at most this global L2 norm before the Adam update
    /// (`torch.nn.utils.clip_grad_norm_`); `None` leaves it as it is.
    pub max_grad_norm: Option<f64>,
    /// DQfD's large-margin loss: per transition the demonstrator's action (`None` for the
    /// agent's own transitions); empty when the batch holds no demonstrations.
    pub expert: Vec<Option<usize>>,
    /// The margin loss's parameters; `None` turns it off.
    pub margin: Option<MarginLoss>,
}

/// DQfD's supervised large-margin loss (Hester et al. 2018, Eq. 2): on a demonstration with
/// the demonstrator's action `a_E`, `max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E)` with `l = margin`
/// for `a != a_E` and 0 for `a_E`, averaged over the batch's demonstrations and weighted. It
/// is zero once `a_E`'s value beats every other action's by the margin, so the greedy action on
/// the demonstrated states is the demonstrator's while the TD loss still shapes the values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct MarginLoss {
    /// `l`, in reward units (mm).
    pub margin: f32,
    /// `lambda`, the loss's weight beside the TD loss.
    pub weight: f32,
}

impl Batch<'_> {
    pub(crate) fn len(&self) -> usize {
        self.states.len()
    }

    fn validate(&self, cfg: &NetConfig) -> Result<()> {
        let n = self.states.len();
        if n == 0 {
            return Err(AgentError::Batch("empty batch".into()));
        }
        let lens = [
            self.actions.len(),
            self.rewards.len(),
            self.next_states.len(),
            self.dones.len(),
        ];
        if lens.iter().any(|&l| l != n) {
            return Err(AgentError::Batch(format!(
                "{n} states but {} actions, {} rewards, {} next states, {} dones",
                lens[0], lens[1], lens[2], lens[3]
            )));
        }
        if !self.steps.is_empty() && self.steps.len() != n {
            return Err(AgentError::Batch(format!(
                "{n} states but {} step counts",
                self.steps.len()
            )));
        }
        if self.steps.contains(&0) {
            return Err(AgentError::Batch("a transition sums 0 rewards".into()));
        }
        if let Some(a) = self.actions.iter().find(|&&a| a >= cfg.actions) {
            return Err(AgentError::Batch(format!(
                "action {a} out of range (network has {})",
                cfg.actions
            )));
        }
        if !GAMMA.allows_num(self.gamma as f64) {
            return Err(AgentError::Batch(format!(
                "gamma {} must be {}",
                self.gamma,
                GAMMA.describe()
            )));
        }
        if let Some(c) = self.max_grad_norm.filter(|c| !(c.is_finite() && *c > 0.0)) {
            return Err(AgentError::Batch(format!(
                "max_grad_norm {c} must be positive and finite"
            )));
        }
        if let Some(r) = self.rewards.iter().find(|r| !r.is_finite()) {
            return Err(AgentError::Batch(format!("non-finite reward {r}")));
        }
        if !self.expert.is_empty() && self.expert.len() != n {
            return Err(AgentError::Batch(format!(
                "{n} states but {} expert labels",
                self.expert.len()
            )));
        }
        if let Some(a) = self.expert.iter().flatten().find(|&&a| a >= cfg.actions) {
            return Err(AgentError::Batch(format!(
                "expert action {a} out of range (network has {})",
                cfg.actions
            )));
        }
        if let Some(m) = self.margin {
            if !(m.margin.is_finite() && m.margin >= 0.0 && m.weight.is_finite() && m.weight >= 0.0)
            {
                return Err(AgentError::Batch(format!(
                    "margin loss {m:?} must have a finite margin and weight >= 0"
                )));
            }
        }
        Ok(())
    }
}

/// What one training step measured.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub(crate) struct StepStats {
    /// The TD loss before the update.
    pub loss: f32,
    /// The weighted large-margin loss before the update (None: no demonstrations or no
    /// margin loss); the step minimised `loss` plus this.
    pub margin_loss: Option<f32>,
    /// Mean over the batch of max_a Q(s, a) from the online network's training forward.
    pub mean_max_q: f32,
    /// Global L2 norm of the gradient before clipping.
    pub grad_norm: f32,
}

impl QNet {
    /// The TD loss graph: training forward on `x`, Q of the taken actions, loss against the
    /// fixed targets `y`. Returns (loss scalar, Q-values `[N, actions]`).
    pub(crate) fn loss_graph(
        &self,
        x: &Tensor,
        previous: Option<&Tensor>,
        actions: &[usize],
        y: &[f64],
        masks: &[Tensor],
        loss: LossKind,
    ) -> Result<(Tensor, Tensor)> {
        let (n, a) = (actions.len(), self.cfg.actions);
        let q = self.forward(x, previous, true, masks)?;
        let mut onehot = vec![0.0f64; n * a];
        for (i, &act) in actions.iter().enumerate() {
            onehot[i * a + act] = 1.0;
        }
        let onehot = Tensor::from_vec(onehot, (n, a), &Device::Cpu)?.to_dtype(self.dtype)?;
        let y = Tensor::from_vec(y.to_vec(), n, &Device::Cpu)?.to_dtype(self.dtype)?;
        let diff = q.mul(&onehot)?.sum(1)?.sub(&y)?;
        let loss = match loss {
            LossKind::Huber => {
                // 0.5 d^2 for |d| < 1, |d| - 0.5 beyond: with c = min(|d|, 1) that is
                // 0.5 c^2 + (|d| - c).
                let ad = diff.abs()?;
                let c = ad.minimum(1.0)?;
                (c.sqr()?.affine(0.5, 0.0)? + ad.sub(&c)?)?.mean_all()?
            }
            LossKind::Mse => diff.sqr()?.mean_all()?,
        };
        Ok((loss, q))
    }

    /// One DQN update on `batch`: targets `r + gamma * (1 - done) * max_a Q_target(s', a)`
    /// (Double DQN: the online network's argmax valued by the target network), computed without
    /// gradients and without dropout; online forward with fresh dropout masks from `rng`; loss
    /// on the taken actions; backward; one Adam update of this network.
    pub(crate) fn train_step(
        &mut self,
        target: &QNet,
        batch: &Batch<'_>,
        opt: &mut Adam,
        rng: &mut impl Rng,
    ) -> Result<StepStats> {
        if target.cfg != self.cfg {
            return Err(AgentError::Config(format!(
                "target network {:?} differs from online {:?}",
                target.cfg, self.cfg
            )));
        }
        batch.validate(&self.cfg)?;
        let (n, a) = (batch.len(), self.cfg.actions);
        let y = self.targets(target, batch)?;
        let (x, prev) = self.inputs(&batch.states)?;
        let masks = self.dropout_masks(n, rng)?;
        let (td, q) = self.loss_graph(&x, prev.as_ref(), &batch.actions, &y, &masks, batch.loss)?;
        let margin = match batch.margin {
            Some(m) => margin_loss(&q, &batch.expert, m)?,
            None => None,
        };
        let total = match &margin {
            Some(m) => td.add(m)?,
            None => td.clone(),
        };
        let grads = total.backward()?;
        let grad_norm = opt.step(&self.parameters(), &grads, batch.max_grad_norm)?;
        let q = q.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let mean_max_q = q.chunks(a).map(|r| r[argmax(r)]).sum::<f32>() / n as f32;
        let scalar =
            |t: &Tensor| -> Result<f32> { Ok(t.to_dtype(DType::F32)?.to_scalar::<f32>()?) };
        Ok(StepStats {
            loss: scalar(&td)?,
            margin_loss: margin.as_ref().map(scalar).transpose()?,
            mean_max_q,
            grad_norm: grad_norm as f32,
        })
    }

    /// One supervised update (behaviour cloning): training forward on `frames` with fresh
    /// dropout masks from `rng`, the mean cross-entropy of the softmax of the outputs against
    /// `labels`, backward, one Adam update. Returns the loss before the update.
    pub(crate) fn cross_entropy_step(
        &mut self,
        frames: &[&[u8]],
        labels: &[usize],
        opt: &mut Adam,
        max_grad_norm: Option<f64>,
        rng: &mut impl Rng,
    ) -> Result<f32> {
        if frames.is_empty() || frames.len() != labels.len() {
            return Err(AgentError::Batch(format!(
                "{} frames but {} labels",
                frames.len(),
                labels.len()
            )));
        }
        if let Some(a) = labels.iter().find(|&&a| a >= self.cfg.actions) {
            return Err(AgentError::Batch(format!(
                "label {a} out of range (network has {})",
                self.cfg.actions
            )));
        }
        let (x, prev) = self.inputs(frames)?;
        let masks = self.dropout_masks(frames.len(), rng)?;
        let logits = self.forward(&x, prev.as_ref(), true, &masks)?;
        let loss = cross_entropy(&logits, labels)?;
        let grads = loss.backward()?;
        opt.step(&self.parameters(), &grads, max_grad_norm)?;
        Ok(loss.to_dtype(DType::F32)?.to_scalar::<f32>()?)
    }

    /// The mean cross-entropy of `frames` against `labels` in eval mode (no dropout, no update).
    pub(crate) fn cross_entropy_loss(&self, frames: &[&[u8]], labels: &[usize]) -> Result<f64> {
        let (x, prev) = self.inputs(frames)?;
        let logits = self.forward(&x, prev.as_ref(), false, &[])?;
        Ok(cross_entropy(&logits, labels)?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?)
    }

    /// The TD targets of `batch` (this network online, `target` the target network), without
    /// gradients and without dropout: the one rule for the training step and the logged loss.
    fn targets(&self, target: &QNet, batch: &Batch<'_>) -> Result<Vec<f64>> {
        let q_next = target.q_flat(&batch.next_states)?;
        let chooser = if batch.double_dqn {
            self.q_flat(&batch.next_states)?
        } else {
            q_next.clone()
        };
        let mut y = td_targets(
            &q_next,
            &chooser,
            self.cfg.actions,
            &batch.rewards,
            &batch.dones,
            &batch.steps,
            batch.gamma,
        );
        if batch.advantage_learning != 0.0 {
            let q_state = target.q_flat(&batch.states)?;
            advantage_learning(
                &mut y,
                &q_state,
                self.cfg.actions,
                &batch.actions,
                batch.advantage_learning,
            );
        }
        Ok(y)
    }

    /// The mean TD loss of `batch` in eval mode (no dropout, no update): what
    /// [`QNet::train_step`] minimises, with the same targets and loss, for logging.
    pub(crate) fn td_loss(&self, target: &QNet, batch: &Batch<'_>) -> Result<f64> {
        if target.cfg != self.cfg {
            return Err(AgentError::Config(format!(
                "target network {:?} differs from online {:?}",
                target.cfg, self.cfg
            )));
        }
        batch.validate(&self.cfg)?;
        let y = self.targets(target, batch)?;
        let q = self.q_flat(&batch.states)?;
        let a = self.cfg.actions;
        let total: f64 = y
            .iter()
            .zip(&batch.actions)
            .enumerate()
            .map(|(i, (&y, &act))| {
                let d = q[i * a + act] as f64 - y;
                match batch.loss {
                    LossKind::Mse => d * d,
                    LossKind::Huber if d.abs() <= 1.0 => 0.5 * d * d,
                    LossKind::Huber => d.abs() - 0.5,
                }
            })
            .sum();
        Ok(total / y.len() as f64)
    }
}

/// Mean cross-entropy of softmax(`logits`) (`[N, actions]`) against `labels`:
/// `logsumexp(z) - z[label]`, with the row maximum taken out (as a constant) for stability.
fn cross_entropy(logits: &Tensor, labels: &[usize]) -> Result<Tensor> {
    let (n, a) = logits.dims2()?;
    let mut onehot = vec![0f32; n * a];
    for (i, &l) in labels.iter().enumerate() {
        onehot[i * a + l] = 1.0;
    }
    let onehot = Tensor::from_vec(onehot, (n, a), &Device::Cpu)?.to_dtype(logits.dtype())?;
    let m = logits.max_keepdim(1)?.detach();
    let shifted = logits.broadcast_sub(&m)?;
    let lse = shifted.exp()?.sum(1)?.log()?;
    let picked = shifted.mul(&onehot)?.sum(1)?;
    Ok(lse.sub(&picked)?.mean_all()?)
}

/// The weighted [`MarginLoss`] of the training Q-values `q` (`[N, actions]`) on the rows with
/// an expert action; `None` when there are none.
fn margin_loss(q: &Tensor, expert: &[Option<usize>], m: MarginLoss) -> Result<Option<Tensor>> {
    let demos = expert.iter().flatten().count();
    if demos == 0 || m.weight == 0.0 {
        return Ok(None);
    }
    let (n, a) = q.dims2()?;
    let mut margins = vec![0f32; n * a];
    let mut onehot = vec![0f32; n * a];
    let mut mask = vec![0f32; n];
    for (i, e) in expert.iter().enumerate() {
        if let Some(e) = *e {
            for k in 0..a {
                if k != e {
                    margins[i * a + k] = m.margin;
                }
            }
            onehot[i * a + e] = 1.0;
            mask[i] = m.weight / demos as f32;
        }
    }
    let dev = &Device::Cpu;
    let dt = q.dtype();
    let margins = Tensor::from_vec(margins, (n, a), dev)?.to_dtype(dt)?;
    let onehot = Tensor::from_vec(onehot, (n, a), dev)?.to_dtype(dt)?;
    let mask = Tensor::from_vec(mask, n, dev)?.to_dtype(dt)?;
    let best = q.add(&margins)?.max(1)?;
    let taken = q.mul(&onehot)?.sum(1)?;
    Ok(Some(best.sub(&taken)?.mul(&mask)?.sum_all()?))
}

/// TD targets `r + gamma^k * (1 - done) * q_next[argmax chooser]`, per transition: `chooser` is
/// `q_next` itself for DQN and the online network's next-state values for Double DQN, `k` the
/// transition's `steps` (1 where `steps` is empty).
pub(crate) fn td_targets(
    q_next: &[f32],
    chooser: &[f32],
    actions: usize,
    rewards: &[f32],
    dones: &[bool],
    steps: &[u32],
    gamma: f32,
) -> Vec<f64> {
    rewards
        .iter()
        .zip(dones)
        .enumerate()
        .map(|(i, (&r, &done))| {
            let k = steps.get(i).map_or(1, |&k| k as i32);
            let best = argmax(&chooser[i * actions..(i + 1) * actions]);
            let bootstrap = if done {
                0.0
            } else {
                q_next[i * actions + best] as f64
            };
            r as f64 + (gamma as f64).powi(k) * bootstrap
        })
        .collect()
}

/// Advantage learning (Bellemare et al. 2016, Eq. 6): lowers each TD target `y[i]` by
/// `alpha * (max_b q_state[i, b] - q_state[i, a_i])`, `q_state` being the target network's values
/// of the transition's own state and `a_i` its action. The greedy action's target is unchanged;
/// every other action's falls by `alpha` times its current gap, so the learnt gaps grow by up to
/// `1 / (1 - alpha)` while the greedy action's value (and so the policy's) stays Q-learning's.
pub(crate) fn advantage_learning(
    y: &mut [f64],
    q_state: &[f32],
    actions: usize,
    taken: &[usize],
    alpha: f32,
) {
    for (i, (y, &a)) in y.iter_mut().zip(taken).enumerate() {
        let row = &q_state[i * actions..(i + 1) * actions];
        let gap = row[argmax(row)] as f64 - row[a] as f64;
        *y -= alpha as f64 * gap;
    }
}

/// Index of the first maximum (NaN never wins).
fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in row.iter().enumerate() {
        if v > row[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn q(rows: &[[f32; 3]]) -> Tensor {
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        Tensor::from_vec(flat, (rows.len(), 3), &Device::Cpu).unwrap()
    }

    #[test]
    fn margin_loss_is_dqfds_hinge_on_demonstrations_only() {
        let m = MarginLoss {
            margin: 0.5,
            weight: 2.0,
        };
        // Row 0: max(1 + 0, 2 + 0.5, 0 + 0.5) - Q(a_E = 0) = 1.5. Row 1 is the agent's own.
        // Row 2: the demonstrator's action already wins by more than the margin: 0.
        let t = q(&[[1.0, 2.0, 0.0], [5.0, -5.0, 0.0], [3.0, 2.0, 0.0]]);
        let loss = margin_loss(&t, &[Some(0), None, Some(0)], m)
            .unwrap()
            .unwrap();
        // Mean over the two demonstrations, times the weight.
        let v = loss.to_scalar::<f32>().unwrap();
        assert!((v - 2.0 * (1.5 + 0.0) / 2.0).abs() < 1e-6, "{v}");
        // No demonstrations, or weight 0: no loss at all.
        assert!(margin_loss(&t, &[None, None, None], m).unwrap().is_none());
        let off = MarginLoss { weight: 0.0, ..m };
        assert!(margin_loss(&t, &[Some(0), None, None], off)
            .unwrap()
            .is_none());
    }

    #[test]
    fn margin_loss_gradient_raises_the_demonstrated_action() {
        let var = candle_core::Var::from_tensor(&q(&[[1.0, 2.0, 0.0]])).unwrap();
        let m = MarginLoss {
            margin: 0.5,
            weight: 1.0,
        };
        let loss = margin_loss(var.as_tensor(), &[Some(0)], m)
            .unwrap()
            .unwrap();
        let g = loss.backward().unwrap();
        let g: Vec<f32> = g
            .get(&var)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        // d/dQ: -1 on the demonstrated action, +1 on the margin-augmented maximum (action 1).
        assert_eq!(g, vec![-1.0, 1.0, 0.0]);
    }

    #[test]
    fn cross_entropy_matches_the_closed_form_and_its_gradient_is_softmax_minus_onehot() {
        let z = [[1.0f32, 2.0, 0.5], [0.0, 0.0, 3.0]];
        let labels = [1usize, 0];
        let var = candle_core::Var::from_tensor(&q(&z)).unwrap();
        let loss = cross_entropy(var.as_tensor(), &labels).unwrap();
        let mut want = 0.0f64;
        let mut grad_want = Vec::new();
        for (row, &l) in z.iter().zip(&labels) {
            let lse = row.iter().map(|&v| (v as f64).exp()).sum::<f64>().ln();
            want += lse - row[l] as f64;
            for (k, &v) in row.iter().enumerate() {
                let p = ((v as f64) - lse).exp();
                grad_want.push((p - if k == l { 1.0 } else { 0.0 }) / 2.0);
            }
        }
        want /= 2.0;
        let got = loss.to_scalar::<f32>().unwrap() as f64;
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        let g: Vec<f32> = loss
            .backward()
            .unwrap()
            .get(&var)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (g, w) in g.iter().zip(&grad_want) {
            assert!((*g as f64 - w).abs() < 1e-6, "{g} vs {w}");
        }
    }

    #[test]
    fn td_targets_bootstrap_unless_terminated() {
        let q_next = [1.0, 5.0, 2.0, /* */ 3.0, 0.0, 4.0];
        let online = [9.0, 0.0, 0.0, /* */ 0.0, 9.0, 0.0];
        let r = [1.0, -1.0];
        let dqn = td_targets(&q_next, &q_next, 3, &r, &[false, false], &[], 0.5);
        assert_eq!(dqn, vec![1.0 + 0.5 * 5.0, -1.0 + 0.5 * 4.0]);
        let double = td_targets(&q_next, &online, 3, &r, &[false, true], &[], 0.5);
        assert_eq!(double, vec![1.0 + 0.5 * 1.0, -1.0]);
        // An n-step transition bootstraps with gamma^steps; steps 1 is the one-step target.
        let n = td_targets(&q_next, &q_next, 3, &r, &[false, false], &[3, 1], 0.5);
        assert_eq!(n, vec![1.0 + 0.125 * 5.0, -1.0 + 0.5 * 4.0]);
    }

    #[test]
    fn advantage_learning_lowers_the_targets_of_non_greedy_actions_by_alpha_times_their_gap() {
        let q_state = [1.0, 5.0, 2.0, /* */ 3.0, 0.0, 4.0];
        let mut y = vec![10.0, 10.0];
        // The first transition took its state's greedy action: unchanged.
        advantage_learning(&mut y, &q_state, 3, &[1, 1], 0.5);
        assert_eq!(y, vec![10.0, 10.0 - 0.5 * (4.0 - 0.0)]);
        let mut z = vec![10.0, 10.0];
        advantage_learning(&mut z, &q_state, 3, &[0, 2], 0.0);
        assert_eq!(z, vec![10.0, 10.0]);
    }
}
