//! The experience replay buffer of Algorithm 1: a bounded ring of transitions
//! `(s, a, R(s, a), s', terminated)`, sampled uniformly with replacement for DQN mini-batches.
//!
//! Memory: a 128 x 128 RGB frame is 49 KB, so 100k transitions holding two private copies each
//! would need ~9.8 GB. Frames are [`Frame`]s (`Arc<[u8]>`): the transition that ends at a frame
//! and the one that starts from it share one allocation, which halves that, and a frame is freed
//! as soon as the last transition naming it is evicted. Producers keep the previous step's
//! `Frame` and pass clones of it (see [`ReplayBuffer::push`]).
//!
//! Bootstrapping: only `terminated` (the marker left the field stop) ends the return; a
//! truncated transition (step limit) still bootstraps from `s'` in Eq. 12, so truncation is not
//! stored at all.

use super::observation::{observation, previous_action};
use crate::dataset::FrameRecord;
use crate::render::{decode_rgb, DecodeError};
use crate::rng::FoveaRng;
use rand::RngExt;
use std::collections::VecDeque;
use std::sync::Arc;

/// One observation as the network reads it (`agent::observation`): its RGB bytes,
/// `resolution * resolution * 3`, top row first (and the previous action's byte for a network
/// that takes it), shared between the transitions that start and end at it.
pub(crate) type Frame = Arc<[u8]>;

/// Why a transition or a dataset cannot go into the buffer.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("replay capacity must be at least 1")]
    ZeroCapacity,
    #[error("frame resolution must be at least 1 pixel")]
    ZeroResolution,
    #[error("frame has {actual} bytes; resolution {resolution} needs {expected}")]
    FrameSize {
        resolution: u32,
        expected: usize,
        actual: usize,
    },
    #[error("cannot sample from an empty replay buffer")]
    Empty,
    #[error("episode {episode} step {step}: PNG frame does not decode: {source}")]
    Png {
        episode: u32,
        step: u32,
        #[source]
        source: png::DecodingError,
    },
    #[error("episode {episode} step {step}: PNG is {found}, expected 8-bit RGB")]
    PngFormat {
        episode: u32,
        step: u32,
        found: String,
    },
    #[error(
        "episode {episode} step {step}: row has an action but the next row is not \
         (episode {episode}, step {next_step}); rows must be ordered by episode and step"
    )]
    MissingNext {
        episode: u32,
        step: u32,
        next_step: u32,
    },
    #[error("episode {episode} step {step}: row has an action but no reward")]
    MissingReward { episode: u32, step: u32 },
}

/// One stored step.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Transition {
    /// Observation the action was taken from.
    pub state: Frame,
    /// Index into the environment's action set.
    pub action: usize,
    /// Eq. 8 reward received after the action, mm (negative distance).
    pub reward: f64,
    /// Observation after the action.
    pub next_state: Frame,
    /// The action ended the episode (marker lost): the target is `reward` alone.
    pub terminated: bool,
    /// Rewards summed in `reward` (`agent::n_step`): 1 for a one-step transition; the target
    /// bootstraps from `next_state` with `gamma^steps`. At most [`MAX_STEPS`].
    pub steps: u32,
}

/// What a learner makes of the one-step transitions read from a dataset before it keeps them
/// (its reward shaping and n-step returns, `dqn::BatchRule::returns`): one transition out per
/// transition in, in order.
pub(crate) type Prepare<'a> = &'a dyn Fn(Vec<Transition>) -> Vec<Transition>;

/// The most rewards one stored transition may sum (the checkpoint keeps `steps - 1` in the 7
/// bits beside the terminated flag; `n_step` is validated to at most 10).
pub(crate) const MAX_STEPS: u32 = 128;

/// A bounded FIFO of transitions: when full, a push evicts the oldest.
#[derive(Debug, Clone)]
pub(crate) struct ReplayBuffer {
    capacity: usize,
    resolution: u32,
    frame_len: usize,
    /// Frames carry the previous action's byte after their pixels.
    previous_action: bool,
    items: VecDeque<Transition>,
}

impl ReplayBuffer {
    /// An empty buffer for `capacity` transitions of `resolution`-pixel square RGB frames, for
    /// a network that does (`previous_action`) or does not take the previous action: its
    /// frames carry one more byte (`agent::observation`). Storage grows with use, not up
    /// front.
    pub(crate) fn with_previous_action(
        capacity: usize,
        resolution: u32,
        previous_action: bool,
    ) -> Result<Self, ReplayError> {
        if capacity == 0 {
            return Err(ReplayError::ZeroCapacity);
        }
        if resolution == 0 {
            return Err(ReplayError::ZeroResolution);
        }
        let side = resolution as usize;
        Ok(ReplayBuffer {
            capacity,
            resolution,
            frame_len: side * side * 3 + usize::from(previous_action),
            previous_action,
            items: VecDeque::new(),
        })
    }

    pub(crate) fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    fn check_frame(&self, f: &[u8]) -> Result<(), ReplayError> {
        if f.len() == self.frame_len {
            Ok(())
        } else {
            Err(ReplayError::FrameSize {
                resolution: self.resolution,
                expected: self.frame_len,
                actual: f.len(),
            })
        }
    }

    /// Appends a transition, evicting the oldest when full. To share frames, build each
    /// observation's [`Frame`] once and pass clones (a pointer copy):
    ///
    /// ```text
    /// let mut s: Frame = env.reset(ep, split).rgb.into();
    /// loop {
    ///     let step = env.step(a);
    ///     let s2: Frame = step.observation.rgb.into();
    ///     buffer.push(Transition { state: s, action: a, reward: step.reward,
    ///                              next_state: s2.clone(), terminated: step.terminated,
    ///                              steps: 1 })?;
    ///     s = s2;
    /// }
    /// ```
    pub(crate) fn push(&mut self, t: Transition) -> Result<(), ReplayError> {
        debug_assert!((1..=MAX_STEPS).contains(&t.steps));
        self.check_frame(&t.state)?;
        self.check_frame(&t.next_state)?;
        if self.items.len() == self.capacity {
            self.items.pop_front();
        }
        self.items.push_back(t);
        Ok(())
    }

    /// A mini-batch of `batch` transitions drawn uniformly with replacement (DQN's usual rule).
    /// The draws depend only on `rng` and the buffer's length.
    pub(crate) fn sample(
        &self,
        batch: usize,
        rng: &mut FoveaRng,
    ) -> Result<Vec<&Transition>, ReplayError> {
        if self.items.is_empty() {
            return Err(ReplayError::Empty);
        }
        let n = self.items.len() as u64;
        Ok((0..batch)
            .map(|_| &self.items[rng.random_range(0..n) as usize])
            .collect())
    }

    /// Rebuilds transitions from a render-stage dataset for offline pre-training and appends
    /// them, in row order. `rows` must be ordered by episode and step (as the datasets are
    /// written). Row `t` with an action gives `(row t image, action, reward, row t+1 image,
    /// terminated)`; rows without an action (an episode's last observation) give none. Only the
    /// frames of transitions that survive the capacity are decoded, and consecutive transitions
    /// share their common frame. Returns the number of transitions the rows contain (more than
    /// were kept when they exceed the capacity). `prepare` turns the kept one-step transitions
    /// into the learner's (shaped, n-step) before they are stored: n-step returns look forward
    /// only, so the last `capacity` transitions make theirs from one another. On error the
    /// buffer is unchanged.
    pub(crate) fn extend_from_frames(
        &mut self,
        rows: &[FrameRecord],
        prepare: Prepare,
    ) -> Result<usize, ReplayError> {
        let (total, kept) = self.transitions_from_frames(rows, self.capacity, prepare)?;
        for (t, _) in kept {
            if self.items.len() == self.capacity {
                self.items.pop_front();
            }
            self.items.push_back(t);
        }
        Ok(total)
    }

    /// The transitions of a render-stage dataset, as [`ReplayBuffer::extend_from_frames`]
    /// builds them, each with the oracle's label of its state (the demonstrator's action for
    /// DQfD's margin loss, whatever action the recording behaviour took): the whole dataset,
    /// for a demonstration set kept apart from the replay ring.
    pub(crate) fn demonstrations_from_frames(
        &self,
        rows: &[FrameRecord],
        prepare: Prepare,
    ) -> Result<Vec<(Transition, usize)>, ReplayError> {
        Ok(self.transitions_from_frames(rows, rows.len(), prepare)?.1)
    }

    /// The last `keep` transitions of `rows`, prepared, with their states' oracle labels, and
    /// the number the rows contain.
    fn transitions_from_frames(
        &self,
        rows: &[FrameRecord],
        keep: usize,
        prepare: Prepare,
    ) -> Result<(usize, Vec<(Transition, usize)>), ReplayError> {
        // Validate the whole structure before decoding anything.
        let mut starts = Vec::new();
        for (i, row) in rows.iter().enumerate() {
            let s = &row.state;
            let Some(action) = s.action else { continue };
            let next_step = s.step + 1;
            let next_ok = rows
                .get(i + 1)
                .is_some_and(|n| n.state.episode == s.episode && n.state.step == next_step);
            if !next_ok {
                return Err(ReplayError::MissingNext {
                    episode: s.episode,
                    step: s.step,
                    next_step,
                });
            }
            let Some(reward) = s.reward else {
                return Err(ReplayError::MissingReward {
                    episode: s.episode,
                    step: s.step,
                });
            };
            starts.push((i, action as usize, reward, s.terminated));
        }
        let total = starts.len();
        let kept = &starts[total.saturating_sub(keep)..];

        // Decode each needed row once (row i+1 serves as next of i and state of i+1).
        let mut needed: Vec<usize> = kept.iter().flat_map(|&(i, ..)| [i, i + 1]).collect();
        needed.dedup(); // `kept` is in row order, so duplicates are adjacent
        let decoded: Vec<Result<(usize, Frame), ReplayError>> = {
            use rayon::prelude::*;
            needed
                .par_iter()
                .map(|&i| {
                    self.decode_row(&rows[i], previous_action(rows, i))
                        .map(|f| (i, f))
                })
                .collect()
        };
        let mut frames: std::collections::HashMap<usize, Frame> =
            std::collections::HashMap::with_capacity(decoded.len());
        for d in decoded {
            let (i, f) = d?;
            frames.insert(i, f);
        }
        let (mut one_step, mut labels) = (Vec::with_capacity(kept.len()), Vec::new());
        for &(i, action, reward, terminated) in kept {
            // Both present: every index in `kept` and its successor was decoded above.
            if let (Some(state), Some(next_state)) = (frames.get(&i), frames.get(&(i + 1))) {
                one_step.push(Transition {
                    state: state.clone(),
                    action,
                    reward,
                    next_state: next_state.clone(),
                    terminated,
                    steps: 1,
                });
                labels.push(rows[i].state.oracle_action as usize);
            }
        }
        let prepared = prepare(one_step);
        debug_assert_eq!(prepared.len(), labels.len());
        Ok((total, prepared.into_iter().zip(labels).collect()))
    }

    /// Row `row`'s frame as the network reads it (`previous`: the action taken before it).
    fn decode_row(&self, row: &FrameRecord, previous: Option<usize>) -> Result<Frame, ReplayError> {
        let (episode, step) = (row.state.episode, row.state.step);
        let rgb = decode_rgb(&row.png)
            .map_err(|e| match e {
                DecodeError::Png(source) => ReplayError::Png {
                    episode,
                    step,
                    source,
                },
                DecodeError::Format(found) => ReplayError::PngFormat {
                    episode,
                    step,
                    found,
                },
            })?
            .rgb;
        let obs = observation(rgb, previous, self.previous_action);
        self.check_frame(&obs)?;
        Ok(obs.into())
    }
}

/// The index of `f` among `frames`, appending it the first time it is seen.
fn intern<'a>(
    f: &'a Frame,
    index: &mut std::collections::HashMap<*const u8, u32>,
    frames: &mut Vec<&'a [u8]>,
) -> u32 {
    *index.entry(f.as_ptr()).or_insert_with(|| {
        frames.push(&f[..]);
        (frames.len() - 1) as u32
    })
}

/// Magic bytes of a saved replay buffer (format version 1).
const FILE_MAGIC: &[u8; 8] = b"FVREPLY1";

impl ReplayBuffer {
    /// Writes the buffer for a training checkpoint: its frames once each (shared frames stay
    /// shared), then the transitions oldest first, so [`ReplayBuffer::read_from`] rebuilds an
    /// identical buffer (same order, same sampling). Little-endian binary: magic, resolution
    /// (u32), capacity (u64), frame count (u64), transition count (u64), the frames, then per
    /// transition `state (u32), action (u32), reward (f64), next_state (u32), flags (u8)`; flags:
    /// bit 0 terminated, bits 1-7 `steps - 1` (so a file written before n-step returns reads as
    /// one-step transitions).
    pub(crate) fn write_to(&self, w: &mut impl std::io::Write) -> std::io::Result<()> {
        let mut index: std::collections::HashMap<*const u8, u32> = Default::default();
        let mut frames: Vec<&[u8]> = Vec::new();
        let mut rows = Vec::with_capacity(self.items.len());
        for t in &self.items {
            let s = intern(&t.state, &mut index, &mut frames);
            let n = intern(&t.next_state, &mut index, &mut frames);
            rows.push((s, n));
        }
        w.write_all(FILE_MAGIC)?;
        w.write_all(&self.resolution.to_le_bytes())?;
        w.write_all(&(self.capacity as u64).to_le_bytes())?;
        w.write_all(&(frames.len() as u64).to_le_bytes())?;
        w.write_all(&(self.items.len() as u64).to_le_bytes())?;
        for f in &frames {
            w.write_all(f)?;
        }
        for (t, (s, n)) in self.items.iter().zip(rows) {
            w.write_all(&s.to_le_bytes())?;
            w.write_all(&(t.action as u32).to_le_bytes())?;
            w.write_all(&t.reward.to_le_bytes())?;
            w.write_all(&n.to_le_bytes())?;
            let steps = t.steps.clamp(1, MAX_STEPS) - 1;
            w.write_all(&[t.terminated as u8 | (steps as u8) << 1])?;
        }
        Ok(())
    }

    /// Reads what [`ReplayBuffer::write_to`] wrote. The stored resolution and capacity must equal
    /// the expected ones (a buffer of another configuration is refused); `previous_action` is
    /// whether its frames carry that byte (the checkpoint's key fixes it).
    pub(crate) fn read_from(
        r: &mut impl std::io::Read,
        capacity: usize,
        resolution: u32,
        previous_action: bool,
    ) -> Result<Self, String> {
        let mut b8 = [0u8; 8];
        let mut b4 = [0u8; 4];
        let io = |e: std::io::Error| format!("truncated or unreadable replay file: {e}");
        r.read_exact(&mut b8).map_err(io)?;
        if &b8 != FILE_MAGIC {
            return Err("not a fovea replay file".into());
        }
        r.read_exact(&mut b4).map_err(io)?;
        let res = u32::from_le_bytes(b4);
        r.read_exact(&mut b8).map_err(io)?;
        let cap = u64::from_le_bytes(b8) as usize;
        if res != resolution || cap != capacity {
            return Err(format!(
                "replay file holds {res} px frames with capacity {cap}, the configuration asks for {resolution} px and {capacity}"
            ));
        }
        r.read_exact(&mut b8).map_err(io)?;
        let n_frames = u64::from_le_bytes(b8) as usize;
        r.read_exact(&mut b8).map_err(io)?;
        let n_items = u64::from_le_bytes(b8) as usize;
        if n_items > capacity || n_frames > 2 * n_items {
            return Err(format!(
                "replay file claims {n_items} transitions and {n_frames} frames for capacity {capacity}"
            ));
        }
        let mut buf = ReplayBuffer::with_previous_action(capacity, resolution, previous_action)
            .map_err(|e| e.to_string())?;
        let mut frames: Vec<Frame> = Vec::with_capacity(n_frames);
        for _ in 0..n_frames {
            let mut f = vec![0u8; buf.frame_len];
            r.read_exact(&mut f).map_err(io)?;
            frames.push(Arc::from(f));
        }
        let frame = |i: u32| {
            frames
                .get(i as usize)
                .cloned()
                .ok_or_else(|| format!("transition names frame {i} of {n_frames}"))
        };
        for _ in 0..n_items {
            r.read_exact(&mut b4).map_err(io)?;
            let state = frame(u32::from_le_bytes(b4))?;
            r.read_exact(&mut b4).map_err(io)?;
            let action = u32::from_le_bytes(b4) as usize;
            r.read_exact(&mut b8).map_err(io)?;
            let reward = f64::from_le_bytes(b8);
            r.read_exact(&mut b4).map_err(io)?;
            let next_state = frame(u32::from_le_bytes(b4))?;
            let mut t = [0u8; 1];
            r.read_exact(&mut t).map_err(io)?;
            buf.items.push_back(Transition {
                state,
                action,
                reward,
                next_state,
                terminated: t[0] & 1 != 0,
                steps: (t[0] >> 1) as u32 + 1,
            });
        }
        Ok(buf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Number of distinct frame allocations `b` holds (for memory accounting: with shared
    /// frames an unbroken run of `n` transitions holds `n + 1`).
    fn distinct_frames(b: &ReplayBuffer) -> usize {
        let mut ptrs: Vec<*const u8> = b
            .items
            .iter()
            .flat_map(|t| [t.state.as_ptr(), t.next_state.as_ptr()])
            .collect();
        ptrs.sort_unstable();
        ptrs.dedup();
        ptrs.len()
    }

    /// Bytes of frame data `b` holds (distinct frames times frame size).
    fn frame_bytes(b: &ReplayBuffer) -> usize {
        distinct_frames(b) * b.frame_len
    }
    use crate::dataset::{LookParams, PixelLabels, SceneParams, Split, StateRecord};
    use crate::render::encode_png;
    use crate::rng::episode_rng;

    const RES: u32 = 4;

    fn frame(tag: u8) -> Frame {
        vec![tag; (RES * RES * 3) as usize].into()
    }

    /// A chain of `n` transitions sharing frames as a producer would build it.
    fn chain(buffer: &mut ReplayBuffer, n: usize) {
        let mut s = frame(0);
        for i in 0..n {
            let s2 = frame((i + 1) as u8);
            buffer
                .push(Transition {
                    state: s,
                    action: i % 4,
                    reward: -(i as f64),
                    next_state: s2.clone(),
                    terminated: false,
                    steps: 1,
                })
                .unwrap();
            s = s2;
        }
    }

    #[test]
    fn ring_evicts_oldest_first_and_frees_their_frames() {
        let mut b = ReplayBuffer::with_previous_action(3, RES, false).unwrap();
        let first = frame(200);
        let weak = Arc::downgrade(&first);
        b.push(Transition {
            state: first,
            action: 0,
            reward: 0.0,
            next_state: frame(201),
            terminated: false,
            steps: 1,
        })
        .unwrap();
        assert!(weak.upgrade().is_some());
        chain(&mut b, 5);
        assert_eq!((b.items.len(), b.capacity), (3, 3));
        let rewards: Vec<f64> = b.items.iter().map(|t| t.reward).collect();
        assert_eq!(
            rewards,
            vec![-2.0, -3.0, -4.0],
            "the last three remain, in order"
        );
        assert!(weak.upgrade().is_none(), "an evicted frame is freed");
        assert_eq!(b.items.front().unwrap().state[0], 2);
    }

    #[test]
    fn consecutive_transitions_share_one_frame() {
        let mut b = ReplayBuffer::with_previous_action(100, RES, false).unwrap();
        chain(&mut b, 10);
        assert_eq!(distinct_frames(&b), 11);
        assert_eq!(frame_bytes(&b), 11 * 48);
        let (t0, t1) = (b.items.front().unwrap(), b.items.get(1).unwrap());
        assert!(Arc::ptr_eq(&t0.next_state, &t1.state));
        // Once full, still one frame per transition plus one.
        let mut small = ReplayBuffer::with_previous_action(4, RES, false).unwrap();
        chain(&mut small, 10);
        assert_eq!(distinct_frames(&small), 5);
    }

    #[test]
    fn wrong_sizes_are_errors() {
        assert!(matches!(
            ReplayBuffer::with_previous_action(0, RES, false),
            Err(ReplayError::ZeroCapacity)
        ));
        assert!(matches!(
            ReplayBuffer::with_previous_action(5, 0, false),
            Err(ReplayError::ZeroResolution)
        ));
        let mut b = ReplayBuffer::with_previous_action(5, RES, false).unwrap();
        let err = b
            .push(Transition {
                state: frame(1),
                action: 0,
                reward: 0.0,
                next_state: vec![0u8; 47].into(),
                terminated: true,
                steps: 1,
            })
            .unwrap_err();
        assert!(
            matches!(
                err,
                ReplayError::FrameSize {
                    expected: 48,
                    actual: 47,
                    ..
                }
            ),
            "{err}"
        );
        assert!(b.is_empty());
        let mut rng = episode_rng(1, "replay-test", 0);
        assert!(matches!(b.sample(4, &mut rng), Err(ReplayError::Empty)));
    }

    #[test]
    fn sampling_is_uniform_with_replacement_and_seeded() {
        let mut b = ReplayBuffer::with_previous_action(8, RES, false).unwrap();
        chain(&mut b, 8);
        let mut rng = episode_rng(5, "replay-test", 0);
        let draws = b.sample(16_000, &mut rng).unwrap();
        let mut counts = [0usize; 8];
        for t in &draws {
            counts[t.state[0] as usize] += 1;
        }
        for c in counts {
            assert!((c as f64 / 2000.0 - 1.0).abs() < 0.1, "counts {counts:?}");
        }
        // With replacement: a batch larger than the buffer works and repeats.
        assert_eq!(b.sample(20, &mut rng).unwrap().len(), 20);
        let pick = |seed| {
            let mut rng = episode_rng(seed, "replay-test", 1);
            b.sample(32, &mut rng)
                .unwrap()
                .iter()
                .map(|t| t.state[0])
                .collect::<Vec<_>>()
        };
        assert_eq!(pick(9), pick(9));
        assert_ne!(pick(9), pick(10));
    }

    fn state(episode: u32, step: u32, action: Option<u8>, terminated: bool) -> StateRecord {
        StateRecord {
            episode,
            step,
            time_s: step as f64 * 0.1,
            split: Split::Train,
            marker_mm: [0.0; 3],
            tip_mm: [0.0; 3],
            tip_camera_mm: [0.0; 3],
            shaft_axis: [0.0, 0.0, 1.0],
            trocar_mm: [0.0; 3],
            eye_centre_mm: [0.0; 3],
            insertion_depth_mm: 0.0,
            tip_retina_distance_mm: 1.0,
            retina_contact: false,
            camera_mm: [0.0; 3],
            camera_quat: [1.0, 0.0, 0.0, 0.0],
            arm_joints: [0.0; 4],
            fov_centre_mm: [0.0; 2],
            centring_error_mm: 0.0,
            marker_visible: true,
            action,
            action_random: action.map(|_| false),
            reward: action.map(|a| -(episode as f64) - a as f64 / 10.0 - step as f64 / 100.0),
            terminated,
            truncated: false,
            oracle_action: 0,
            params: SceneParams::default(),
        }
    }

    /// A frame whose bytes encode (episode, step), as PNG.
    fn row(episode: u32, step: u32, action: Option<u8>, terminated: bool) -> FrameRecord {
        let mut rgb = vec![0u8; (RES * RES * 3) as usize];
        rgb[0] = episode as u8;
        rgb[1] = step as u8;
        rgb[2] = 77;
        FrameRecord {
            state: state(episode, step, action, terminated),
            png: encode_png(&rgb, RES).unwrap(),
            resolution: RES,
            pixels: PixelLabels::default(),
            look: LookParams::default(),
        }
    }

    /// Episode 0: three actions then truncation's last row; episode 1: terminated after two.
    fn dataset() -> Vec<FrameRecord> {
        vec![
            row(0, 0, Some(1), false),
            row(0, 1, Some(2), false),
            row(0, 2, Some(3), false),
            row(0, 3, None, false),
            row(1, 0, Some(0), false),
            row(1, 1, Some(1), true),
            row(1, 2, None, false),
        ]
    }

    #[test]
    fn offline_frames_carry_the_previous_action_for_a_network_that_takes_it() {
        let rows = dataset();
        let mut b = ReplayBuffer::with_previous_action(10, RES, true).unwrap();
        assert_eq!(b.extend_from_frames(&rows, &|ts| ts).unwrap(), 5);
        let px = (RES * RES * 3) as usize;
        let none = crate::agent::net::NO_PREVIOUS_ACTION;
        assert!(b
            .items
            .iter()
            .all(|t| t.state.len() == px + 1 && t.next_state.len() == px + 1));
        // Each state's byte is the action before it (none at an episode's start), and each next
        // state's is the transition's own action.
        let got: Vec<(u8, usize, u8)> = b
            .items
            .iter()
            .map(|t| (t.state[px], t.action, t.next_state[px]))
            .collect();
        assert_eq!(
            got,
            [(none, 1, 1), (1, 2, 2), (2, 3, 3), (none, 0, 0), (0, 1, 1)]
        );
        // The frames are still shared along each episode.
        assert_eq!(distinct_frames(&b), 7);
    }

    #[test]
    fn offline_transitions_get_the_learners_reward_shaping() {
        // Offline seeding used to push terminated transitions without the lost-marker penalty.
        let rows = dataset();
        let mut plain = ReplayBuffer::with_previous_action(100, RES, false).unwrap();
        plain.extend_from_frames(&rows, &|ts| ts).unwrap();
        let shaping = crate::agent::dqn::Shaping { penalty_mm: 10.0 };
        let mut shaped = ReplayBuffer::with_previous_action(100, RES, false).unwrap();
        shaped
            .extend_from_frames(&rows, &|mut ts| {
                ts.iter_mut().for_each(|t| shaping.apply(t));
                ts
            })
            .unwrap();
        assert!(plain.items.iter().any(|t| t.terminated));
        for (a, b) in plain.items.iter().zip(shaped.items.iter()) {
            let want = if a.terminated {
                a.reward - 10.0
            } else {
                a.reward
            };
            assert_eq!(b.reward, want);
        }
    }

    #[test]
    fn frames_dataset_rebuilds_transitions() {
        let rows = dataset();
        let mut b = ReplayBuffer::with_previous_action(100, RES, false).unwrap();
        assert_eq!(b.extend_from_frames(&rows, &|ts| ts).unwrap(), 5);
        assert_eq!(b.items.len(), 5);
        let got: Vec<(u8, u8, usize, u8, u8, bool)> = b
            .items
            .iter()
            .map(|t| {
                (
                    t.state[0],
                    t.state[1],
                    t.action,
                    t.next_state[0],
                    t.next_state[1],
                    t.terminated,
                )
            })
            .collect();
        assert_eq!(
            got,
            vec![
                (0, 0, 1, 0, 1, false),
                (0, 1, 2, 0, 2, false),
                (0, 2, 3, 0, 3, false),
                (1, 0, 0, 1, 1, false),
                (1, 1, 1, 1, 2, true),
            ]
        );
        assert_eq!(b.items.get(4).unwrap().reward, -1.0 - 0.1 - 0.01);
        assert!(b
            .items
            .iter()
            .all(|t| t.state[2] == 77 && t.state.len() == 48));
        // One frame per row: episode 0 has 4 rows, episode 1 has 3.
        assert_eq!(distinct_frames(&b), 7);
    }

    #[test]
    fn frames_dataset_over_capacity_keeps_the_newest() {
        let rows = dataset();
        let mut full = ReplayBuffer::with_previous_action(100, RES, false).unwrap();
        full.extend_from_frames(&rows, &|ts| ts).unwrap();
        let mut small = ReplayBuffer::with_previous_action(2, RES, false).unwrap();
        chain(&mut small, 2); // old content, evicted
        assert_eq!(small.extend_from_frames(&rows, &|ts| ts).unwrap(), 5);
        let tail: Vec<&Transition> = full.items.iter().skip(3).collect();
        assert_eq!(small.items.iter().collect::<Vec<_>>(), tail);
        // Fewer new transitions than the capacity: older content is evicted oldest first.
        let mut mixed = ReplayBuffer::with_previous_action(4, RES, false).unwrap();
        chain(&mut mixed, 3);
        mixed.extend_from_frames(&rows[4..], &|ts| ts).unwrap();
        assert_eq!(mixed.items.len(), 4);
        assert_eq!(mixed.items.front().unwrap().reward, -1.0);
        assert!(mixed.items.get(3).unwrap().terminated);
    }

    #[test]
    fn malformed_datasets_are_rejected_without_changes() {
        let mut b = ReplayBuffer::with_previous_action(10, RES, false).unwrap();
        let mut rows = dataset();
        rows.remove(3); // episode 0's last row
        let err = b.extend_from_frames(&rows, &|ts| ts).unwrap_err();
        assert!(
            matches!(
                err,
                ReplayError::MissingNext {
                    episode: 0,
                    step: 2,
                    ..
                }
            ),
            "{err}"
        );
        let mut rows = dataset();
        rows.swap(0, 1);
        assert!(b.extend_from_frames(&rows, &|ts| ts).is_err());
        let mut rows = dataset();
        rows[1].state.reward = None;
        assert!(matches!(
            b.extend_from_frames(&rows, &|ts| ts),
            Err(ReplayError::MissingReward { .. })
        ));
        let mut rows = dataset();
        rows[2].png.truncate(20);
        assert!(matches!(
            b.extend_from_frames(&rows, &|ts| ts),
            Err(ReplayError::Png { step: 2, .. })
        ));
        let mut rows = dataset();
        rows[2].png = encode_png(&[0u8; 75], 5).unwrap();
        assert!(matches!(
            b.extend_from_frames(&rows, &|ts| ts),
            Err(ReplayError::FrameSize { actual: 75, .. })
        ));
        let mut rows = dataset();
        rows[2].png = grey_png();
        assert!(matches!(
            b.extend_from_frames(&rows, &|ts| ts),
            Err(ReplayError::PngFormat { step: 2, .. })
        ));
        assert!(b.is_empty());
    }

    /// A valid 4 x 4 greyscale PNG (not the RGB the buffer expects).
    fn grey_png() -> Vec<u8> {
        let mut out = Vec::new();
        let mut enc = png::Encoder::new(&mut out, RES, RES);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().unwrap();
        w.write_image_data(&[9u8; (RES * RES) as usize]).unwrap();
        w.finish().unwrap();
        out
    }

    #[test]
    fn a_saved_buffer_reads_back_identical_with_frames_still_shared() {
        let mut b = ReplayBuffer::with_previous_action(5, RES, false).unwrap();
        chain(&mut b, 7); // wraps: the oldest two are evicted
        let mut bytes = Vec::new();
        b.write_to(&mut bytes).unwrap();
        let back = ReplayBuffer::read_from(&mut bytes.as_slice(), 5, RES, false).unwrap();
        assert_eq!(
            back.items.iter().collect::<Vec<_>>(),
            b.items.iter().collect::<Vec<_>>()
        );
        assert_eq!(distinct_frames(&back), distinct_frames(&b));
        let mut r1 = crate::rng::episode_rng(1, "replay-io", 0);
        let mut r2 = crate::rng::episode_rng(1, "replay-io", 0);
        assert_eq!(
            b.sample(9, &mut r1).unwrap(),
            back.sample(9, &mut r2).unwrap()
        );
        // n-step transitions keep their step count beside the terminated flag.
        let mut n = ReplayBuffer::with_previous_action(5, RES, false).unwrap();
        chain(&mut n, 3);
        n.items[0].steps = 3;
        n.items[1].steps = MAX_STEPS;
        n.items[1].terminated = true;
        let mut nb = Vec::new();
        n.write_to(&mut nb).unwrap();
        let back = ReplayBuffer::read_from(&mut nb.as_slice(), 5, RES, false).unwrap();
        assert_eq!(
            back.items.iter().collect::<Vec<_>>(),
            n.items.iter().collect::<Vec<_>>()
        );
        // Another configuration, a truncated file or foreign bytes are refused.
        assert!(ReplayBuffer::read_from(&mut bytes.as_slice(), 6, RES, false).is_err());
        assert!(ReplayBuffer::read_from(&mut &bytes[..bytes.len() - 3], 5, RES, false).is_err());
        assert!(ReplayBuffer::read_from(&mut &b"not a replay"[..], 5, RES, false).is_err());
    }
}
