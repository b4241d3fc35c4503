//! N environments of one spec stepped together on a rayon pool of the pipeline's `threads`:
//! the native form of Gymnasium's vector environment. Sub-environment `i` plays episodes
//! `first + i, first + i + N, ...` of the spec's scene stream, so a batch's episodes are
//! distinct and fixed by `first` and N alone, whatever the thread count.
//!
//! Autoreset follows Gymnasium's default (`AutoresetMode.NEXT_STEP`): the step that ends a
//! sub-environment's episode returns its last frame; the next `step` resets it instead of
//! acting (reward 0, neither terminated nor truncated) and returns the new episode's first
//! frame.

use super::{Env, EnvSpec, GymError, Observation, Transition};
use rayon::prelude::*;
use std::sync::Arc;

/// One sub-environment's result of a batch step.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchStep {
    pub transition: Transition,
    /// This step reset the sub-environment (its action was ignored).
    pub reset: bool,
}

/// N environments and the pool that steps them.
pub struct Batch {
    envs: Vec<Env>,
    /// Sub-environments whose episode ended on the previous step.
    ended: Vec<bool>,
    pool: rayon::ThreadPool,
}

impl Batch {
    /// `n` environments of `spec`, the first playing episode `first`.
    pub fn new(spec: Arc<EnvSpec>, n: usize, first: u32) -> Result<Batch, GymError> {
        let stride = u32::try_from(n)
            .ok()
            .filter(|&n| n >= 1)
            .ok_or_else(|| GymError::Invalid(format!("a batch of {n} environments")))?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(spec.threads())
            .build()
            .map_err(|e| GymError::Invalid(format!("cannot start the batch's threads: {e}")))?;
        let envs = (0..stride)
            .map(|i| Env::new(spec.clone(), first.saturating_add(i), stride))
            .collect();
        Ok(Batch {
            envs,
            ended: vec![false; n],
            pool,
        })
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn spec(&self) -> &EnvSpec {
        self.envs[0].spec()
    }

    /// Resets every sub-environment: to episodes `first + i` if `first` is given (and their
    /// sequences restart there), else to each one's next episode.
    pub fn reset(&mut self, first: Option<u32>) -> Result<Vec<Observation>, GymError> {
        let n = self.envs.len() as u32;
        if let Some(f) = first {
            if f.checked_add(n - 1).is_none() {
                return Err(GymError::Invalid(format!(
                    "episode {f} + {n} environments is past the scene stream's last index"
                )));
            }
        }
        self.ended.iter_mut().for_each(|e| *e = false);
        let envs = &mut self.envs;
        self.pool.install(|| {
            envs.par_iter_mut()
                .enumerate()
                .map(|(i, env)| env.reset(first.map(|f| f + i as u32)))
                .collect()
        })
    }

    /// One action per sub-environment (checked before any is applied).
    pub fn step(&mut self, actions: &[i64]) -> Result<Vec<BatchStep>, GymError> {
        if actions.len() != self.envs.len() {
            return Err(GymError::Invalid(format!(
                "{} actions for {} environments",
                actions.len(),
                self.envs.len()
            )));
        }
        for &a in actions {
            self.spec().check_action(a)?;
        }
        let (envs, ended) = (&mut self.envs, &mut self.ended);
        self.pool.install(|| {
            envs.par_iter_mut()
                .zip(ended.par_iter_mut())
                .zip(actions.par_iter())
                .map(|((env, ended), &a)| {
                    let out = if *ended {
                        let observation = env.reset(None)?;
                        BatchStep {
                            transition: Transition {
                                observation,
                                reward_mm: 0.0,
                                terminated: false,
                                truncated: false,
                            },
                            reset: true,
                        }
                    } else {
                        BatchStep {
                            transition: env.step(a)?,
                            reset: false,
                        }
                    };
                    *ended = out.transition.terminated || out.transition.truncated;
                    Ok(out)
                })
                .collect()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(threads: usize) -> Arc<EnvSpec> {
        let text = format!(
            r#"
name: batchtiny
seed: 3
threads: {threads}
stages:
  simulate: {{kind: simulate, episodes: 10, steps_per_episode: 4}}
  render: {{kind: render, inputs: [simulate], resolution: 16}}
  learn: {{kind: train, inputs: [simulate, render], agent: tabular, episodes: 3}}
"#
        );
        let p = crate::pipeline::parse(&text, "batchtiny.yaml").unwrap();
        Arc::new(EnvSpec::new(&p, "train", None, false).unwrap())
    }

    #[test]
    fn a_batch_is_its_environments_stepped_alone_with_next_step_autoreset() {
        let n = 3;
        let mut batch = Batch::new(spec(2), n, 10).unwrap();
        let first = batch.reset(None).unwrap();
        let mut alone: Vec<Env> = (0..n as u32)
            .map(|i| Env::new(spec(1), 10 + i, 3))
            .collect();
        for (i, env) in alone.iter_mut().enumerate() {
            assert_eq!(env.reset(None).unwrap(), first[i]);
            assert_eq!(first[i].labels.episode, 10 + i as u32);
        }
        let mut ended = vec![false; n];
        let mut resets = 0;
        for t in 0..12 {
            let actions: Vec<i64> = (0..n as i64).map(|i| (t + i) % 4).collect();
            let out = batch.step(&actions).unwrap();
            for i in 0..n {
                let want = if ended[i] {
                    let o = alone[i].reset(None).unwrap();
                    // The sub-environment's sequence: 10 + i, 13 + i, 16 + i, ...
                    assert_eq!((o.labels.episode - 10) % 3, i as u32);
                    resets += 1;
                    (o, 0.0, false)
                } else {
                    let s = alone[i].step(actions[i]).unwrap();
                    let end = s.terminated || s.truncated;
                    (s.observation, s.reward_mm, end)
                };
                assert_eq!(out[i].reset, ended[i]);
                assert_eq!(out[i].transition.observation, want.0);
                assert_eq!(out[i].transition.reward_mm, want.1);
                ended[i] = want.2;
            }
        }
        assert!(
            resets >= n,
            "every sub-environment ended an episode of 4 steps"
        );
    }

    #[test]
    fn bad_actions_are_refused_before_any_is_applied() {
        let mut batch = Batch::new(spec(2), 2, 0).unwrap();
        let start = batch.reset(None).unwrap();
        let e = batch.step(&[0, 9]).unwrap_err().to_string();
        assert!(e.contains("action 9"), "{e}");
        assert!(batch
            .step(&[0])
            .unwrap_err()
            .to_string()
            .contains("1 actions for 2"));
        // Nothing moved: stepping now is the first step from the reset frames.
        let mut env = Env::new(spec(1), 0, 2);
        assert_eq!(env.reset(None).unwrap(), start[0]);
        let want = env.step(1).unwrap();
        assert_eq!(batch.step(&[1, 1]).unwrap()[0].transition, want);
        assert!(Batch::new(spec(1), 0, 0).is_err());
    }
}
