//! N environments of one spec stepped together on a rayon pool of the pipeline's `threads`:
//! the native form of Gymnasium's vector environment. Sub-environment `i` plays episodes
//! `first + i, first + i + N, ...` of the spec's scene stream, so a batch's episodes are
//! distinct and fixed by `first` and N alone, whatever the thread count.
//!
//! Autoreset follows Gymnasium's default (`AutoresetMode.NEXT_STEP`): the step that ends a
//! sub-environment's episode returns its last frame; the next `step` resets it instead of
//! acting (reward 0, neither terminated nor truncated) and returns the new episode's first
//! frame.
//!
//! Memory: a batch's size is estimated before anything is allocated ([`memory_bytes`]) and
//! refused past half of this machine's memory ([`Batch::new`]), so too many environments are
//! an error naming both figures instead of an allocation failure that aborts the process
//! (and with it the Python interpreter).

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

/// Bytes of one running environment that do not grow with the resolution: the scene's state,
/// the renderer's fundus texture and light grid.
pub const SCENE_STATE_BYTES: u64 = 230_000;

/// Bytes per pixel of one running environment: the renderer's working planes, the noise
/// source and the frame's copies alive at a step's peak (the environment's latest frame, the
/// step's observation, the joined batch, the Python `bytearray` and the one before it).
pub const BYTES_PER_PIXEL: u64 = 280;

/// Estimated peak memory of `n` environments of `spec` stepped from Python, bytes: an upper
/// bound of the measured resident-set growth per environment after a reset and three steps
/// from Python (2000 environments up to 96 px, 1000 at 128, 200 at 256), which was 271 KB at
/// 16 px, 317 KB at 24, 955 KB at 64, 2.25 MB at 96, 4.04 MB at 128 and 18.1 MB at 256
/// (estimated: 302 KB, 391 KB, 1.38 MB, 2.81 MB, 4.82 MB, 18.6 MB).
pub fn memory_bytes(spec: &EnvSpec, n: u64) -> u128 {
    let pixels = u128::from(spec.resolution()).pow(2);
    u128::from(n) * (u128::from(SCENE_STATE_BYTES) + u128::from(BYTES_PER_PIXEL) * pixels)
}

/// Refuses `n` environments whose [`memory_bytes`] exceed half of `physical_bytes` (the
/// learner beside them, its replay buffer and network, needs the rest); no check where the
/// machine's memory is unknown.
fn check_memory(spec: &EnvSpec, n: u64, physical_bytes: Option<u64>) -> Result<(), GymError> {
    let Some(physical) = physical_bytes else {
        return Ok(());
    };
    let (need, cap) = (memory_bytes(spec, n), u128::from(physical / 2));
    if need <= cap {
        return Ok(());
    }
    let gib = |b: u128| b as f64 / (1u64 << 30) as f64;
    let per_env = memory_bytes(spec, 1);
    Err(GymError::Invalid(format!(
        "{n} environments at {} px need about {:.1} GiB ({per_env} bytes each), more than the \
         cap of {:.1} GiB (half of this machine's {:.1} GiB of memory); use at most {} \
         environments",
        spec.resolution(),
        gib(need),
        gib(cap),
        gib(u128::from(physical)),
        cap / per_env
    )))
}

/// N environments and the pool that steps them.
pub struct Batch {
    envs: Vec<Env>,
    /// Sub-environments whose episode ended on the previous step.
    ended: Vec<bool>,
    pool: rayon::ThreadPool,
}

impl Batch {
    /// `n` environments of `spec`, the first playing episode `first`: at least 1, at most
    /// `u32::MAX` (each plays its own episodes of a `u32` stream), and within the memory cap
    /// ([`memory_bytes`]), all checked before anything is allocated.
    pub fn new(spec: Arc<EnvSpec>, n: usize, first: u32) -> Result<Batch, GymError> {
        let stride = u32::try_from(n).ok().filter(|&n| n >= 1).ok_or_else(|| {
            GymError::Invalid(format!(
                "a batch of {n} environments: expected 1 to {}",
                u32::MAX
            ))
        })?;
        check_memory(&spec, n as u64, crate::memory::physical_memory_bytes())?;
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

    #[test]
    fn too_many_environments_are_refused_before_any_is_made() {
        let spec = spec(1);
        let one = memory_bytes(&spec, 1);
        assert_eq!(one, (SCENE_STATE_BYTES + BYTES_PER_PIXEL * 16 * 16) as u128);
        assert_eq!(memory_bytes(&spec, 1000), 1000 * one);
        // Within half of a machine: fine; one environment more: refused, naming both figures.
        let machine = 2 * 1000 * one as u64;
        assert!(check_memory(&spec, 1000, Some(machine)).is_ok());
        let e = check_memory(&spec, 1001, Some(machine))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("1001 environments at 16 px") && e.contains("at most 1000"),
            "{e}"
        );
        assert!(
            check_memory(&spec, 1001, None).is_ok(),
            "unknown memory: no cap"
        );
        // More than any machine holds, at once (issue 26: 200,000 aborted the interpreter).
        let e = Batch::new(spec.clone(), u32::MAX as usize, 0)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("GiB"), "{e}");
        let e = Batch::new(spec, u32::MAX as usize + 1, 0)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("expected 1 to 4294967295"), "{e}");
    }
}
