"""fovea's simulated retinal-surgery scene as a Gymnasium environment, and fovea's held-out
evaluation for policies written in Python.

    import fovea
    env = fovea.make_env("pipelines/quick.yaml", split="train", seed=0)
    obs, info = env.reset()               # uint8 (H, W, 3) microscope frame, exact labels
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    fovea.evaluate(lambda frames: my_net(frames).argmax(1), pipeline="pipelines/quick.yaml",
                   out="runs/mine")       # metrics.json + predictions.parquet, as fovea's

The scene, its frames, rewards and labels are computed by the fovea library (the native module
``fovea._fovea``); nothing here re-implements them. Anything fovea refuses (an unknown override,
a wrong split, an action outside the action set, a seed, count or name of the wrong type or out
of range, a vector env too large for this machine's memory, a call after ``close()``) raises
:class:`FoveaError` (a ``ValueError``) with fovea's own message.
"""

from __future__ import annotations

import json
import operator
from typing import Any, Callable, Mapping, Optional

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _fovea
from ._fovea import FoveaError

__all__ = [
    "FoveaEnv",
    "FoveaError",
    "FoveaVectorEnv",
    "ENV_ID",
    "evaluate",
    "make_env",
    "make_vector_env",
]

# Label keys whose values are vectors (info holds them as float64 arrays).
_VECTORS = ("marker_offset_mm", "marker_offset_px", "tip_mm")


def _settings(overrides: Optional[Mapping[str, Any]]) -> list[str]:
    """`{"stages.render.resolution": 32}` as `-S` settings. JSON is YAML, so a value is read
    back exactly as `fovea run -S PATH=VALUE` would read it, and checked the same way."""
    if overrides is None:
        return []
    if not isinstance(overrides, Mapping):
        raise FoveaError(f"overrides must be a mapping of field paths to values, not {type(overrides).__name__}")
    settings = []
    for path, value in overrides.items():
        try:
            settings.append(f"{path}={json.dumps(value)}")
        except (TypeError, ValueError) as e:
            raise FoveaError(f"overrides[{path!r}] = {value!r}: {e}") from None
    return settings


def _spec(pipeline, split, stage, overrides, lost_marker_penalty) -> "_fovea.Spec":
    # Types and ranges are checked natively (fovea._fovea), each with fovea's message.
    return _fovea.Spec(pipeline, split, stage, _settings(overrides), bool(lost_marker_penalty))


def _action(action) -> int:
    # operator.index takes Python and numpy integers and refuses floats (1.5 is not action 1).
    try:
        return operator.index(action)
    except TypeError:
        arr = np.asarray(action)
        if arr.shape == () and np.issubdtype(arr.dtype, np.integer):
            return int(arr)
        raise FoveaError(f"action {action!r}: an action is an integer index into the action set") from None


def _info(labels: dict) -> dict:
    return {k: (np.asarray(v, dtype=np.float64) if k in _VECTORS else v) for k, v in labels.items()}


class FoveaEnv(gym.Env):
    """One fovea scene. Observations are the render stage's frames (``uint8``, ``(H, W, 3)``);
    actions index ``action_names`` (``Discrete(4)``, 5 with ``stay``); the reward is Eq. 8 in mm
    (the negative centring error after the action), less the train stage's lost-marker penalty
    on a terminating step when ``lost_marker_penalty`` is on. ``terminated``: the marker left
    the field stop; ``truncated``: the step limit. ``info`` holds the exact labels (marker
    offset in mm and px, oracle action, tip, retina contact, and ``episode_index``: not
    ``episode``, which Gymnasium's and SB3's episode statistics use).

    Episodes: ``reset(seed=k)`` plays episode ``k`` of the split's scene stream (the train
    stage's for ``split="train"``, never an evaluation scene; the evaluate stage's validation
    scenes for ``"val"`` and its held-out test scenes for ``"test"``); ``reset()`` plays the
    next episode after the last one.

    ``close()`` frees the scene; ``step``, ``reset`` and ``render`` after it raise
    :class:`FoveaError`, and a second ``close()`` does nothing.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, pipeline="pipelines/quick.yaml", split="train", seed=0, overrides=None,
                 stage=None, lost_marker_penalty=False, render_mode="rgb_array"):
        if render_mode not in (None, "rgb_array"):
            raise FoveaError(f"render_mode {render_mode!r}: fovea renders \"rgb_array\" frames")
        self.fovea_spec = _spec(pipeline, split, stage, overrides, lost_marker_penalty)
        self._env = _fovea.Env(self.fovea_spec, 0 if seed is None else seed, 1)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.fovea_spec.control_period_s}
        res = self.fovea_spec.resolution
        self._shape = (res, res, 3)
        self.observation_space = spaces.Box(0, 255, self._shape, np.uint8)
        self.action_names = list(self.fovea_spec.action_names)
        self.action_space = spaces.Discrete(len(self.action_names))

    def _frame(self, rgb) -> np.ndarray:
        return np.frombuffer(rgb, dtype=np.uint8).reshape(self._shape)

    def reset(self, *, seed=None, options=None):
        # fovea checks the seed first (Gymnasium's seeding takes any integer).
        rgb, labels = self._env.reset(seed)
        super().reset(seed=seed)
        return self._frame(rgb), _info(labels)

    def step(self, action):
        rgb, reward, terminated, truncated, labels = self._env.step(_action(action))
        return self._frame(rgb), reward, terminated, truncated, _info(labels)

    def render(self):
        rgb = self._env.frame()
        return None if rgb is None else self._frame(rgb)

    def close(self):
        self._env.close()
        super().close()


class FoveaVectorEnv(VectorEnv):
    """``num_envs`` fovea scenes stepped together in Rust on the pipeline's thread pool (the
    GIL released). Sub-environment ``i`` plays episodes ``seed + i, seed + i + N, ...``.
    Autoreset is Gymnasium's default, ``NEXT_STEP``: the step after an episode ends resets that
    environment (its action ignored, reward 0). ``info`` holds each label as an array over the
    environments, with Gymnasium's ``_key`` masks.

    Memory: ``memory_bytes`` is the estimated peak of all ``num_envs`` scenes and their frames;
    more than half of this machine's memory is refused with :class:`FoveaError` before
    anything is allocated. ``close()`` frees them; ``step`` and ``reset`` after it raise
    :class:`FoveaError`, and a second ``close()`` does nothing."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": ["rgb_array"]}

    def __init__(self, num_envs, pipeline="pipelines/quick.yaml", split="train", seed=0,
                 overrides=None, stage=None, lost_marker_penalty=False):
        self.fovea_spec = _spec(pipeline, split, stage, overrides, lost_marker_penalty)
        self._env = _fovea.VecEnv(self.fovea_spec, num_envs, 0 if seed is None else seed)
        self.num_envs = operator.index(num_envs)
        self.memory_bytes = self.fovea_spec.vector_memory_bytes(self.num_envs)
        res = self.fovea_spec.resolution
        self._shape = (self.num_envs, res, res, 3)
        self.action_names = list(self.fovea_spec.action_names)
        self.single_observation_space = spaces.Box(0, 255, (res, res, 3), np.uint8)
        self.single_action_space = spaces.Discrete(len(self.action_names))
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = "rgb_array"
        self._mask = np.ones(self.num_envs, dtype=bool)
        self._mask.flags.writeable = False
        self._last = None

    def _infos(self, labels: dict) -> dict:
        out = {}
        for k, v in labels.items():
            out[k] = np.asarray(v)
            out["_" + k] = self._mask
        return out

    def reset(self, *, seed=None, options=None):
        # seed: one integer, the first environment's episode (the others follow).
        rgb, labels = self._env.reset(seed)
        self._last = np.frombuffer(rgb, dtype=np.uint8).reshape(self._shape)
        return self._last, self._infos(labels)

    def step(self, actions):
        acts = np.asarray(actions)
        if not np.issubdtype(acts.dtype, np.integer) or acts.shape != (self.num_envs,):
            raise FoveaError(
                f"actions: {self.num_envs} integer action indices, got shape {acts.shape} of {acts.dtype}")
        rgb, rewards, terminated, truncated, _reset, labels = self._env.step(acts.tolist())
        self._last = np.frombuffer(rgb, dtype=np.uint8).reshape(self._shape)
        return (self._last, np.asarray(rewards, dtype=np.float64), np.asarray(terminated),
                np.asarray(truncated), self._infos(labels))

    def render(self):
        return self._last

    def close_extras(self, **kwargs):
        # Gymnasium's VectorEnv.close calls this once, then sets `closed`.
        self._env.close()
        self._last = None


# Registered so that `gymnasium.make(ENV_ID, pipeline=...)` works, and so that environments
# carry a spec (Gymnasium's checker re-creates one through it to test each render mode).
ENV_ID = "fovea/Scene-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="fovea:FoveaEnv")


def make_env(pipeline="pipelines/quick.yaml", split="train", seed=0, overrides=None, stage=None,
             lost_marker_penalty=False, render_mode="rgb_array") -> FoveaEnv:
    """A :class:`FoveaEnv` of ``pipeline``'s scene.

    ``split``: ``"train"`` (the train stage ``stage``'s scenes, default the first train stage),
    ``"val"`` (evaluate stage ``stage``'s validation scenes and step limit: develop here) or
    ``"test"`` (its held-out test scenes: the sealed test). ``seed``: the
    first episode's index. ``overrides``: field paths to values, as ``fovea run -S`` takes them
    (``{"stages.render.resolution": 128}``), checked the same way.
    """
    return gym.make(ENV_ID, pipeline=pipeline, split=split, seed=seed, overrides=overrides,
                    stage=stage, lost_marker_penalty=lost_marker_penalty, render_mode=render_mode,
                    disable_env_checker=True).unwrapped


def make_vector_env(num_envs, pipeline="pipelines/quick.yaml", split="train", seed=0,
                    overrides=None, stage=None, lost_marker_penalty=False) -> FoveaVectorEnv:
    """:class:`FoveaVectorEnv`: ``num_envs`` scenes as :func:`make_env` makes one, stepped in
    parallel in Rust."""
    return FoveaVectorEnv(num_envs, pipeline, split, seed, overrides, stage, lost_marker_penalty)


def evaluate(policy: Callable, pipeline="pipelines/quick.yaml", out="evaluation", root=".",
             stage=None, name="python", overrides=None, with_labels=False) -> dict:
    """Scores ``policy`` exactly as the evaluate stage scores fovea's own: it plays the
    evaluate stage's held-out test scenes (closed loop, one frame per call) and labels the
    render stage's test split (open loop, batches of up to 64 frames), then writes
    ``metrics.json`` and ``predictions.parquet`` into ``out`` with the same keys and columns, so
    ``fovea diff`` and the report compare it with fovea's DQN, servo and oracle.

    ``policy(frames)`` gets a ``uint8`` array ``(B, H, W, 3)`` and returns ``B`` integer actions,
    or ``(actions, scores)`` with ``scores`` ``(B, n_actions)``, not negative (normalised to sum
    to 1; they feed the ROC curves; without them all weight is on the chosen action). With
    ``with_labels=True`` it is called as ``policy(frames, labels)``, ``labels`` a dict of arrays
    (``oracle_action``, ``marker_offset_px``, ...), for baselines that read the exact state.
    The render stage's outputs must exist under ``root`` (``fovea run PIPELINE --until RENDER``).
    Returns the paths written and the number of prediction rows.

    It scores on the split the evaluate stage names (``split: test`` unless the pipeline or
    ``overrides={"stages.evaluate.split": "val"}`` says ``val``); an evaluation on the test is
    recorded in the pipeline's test ledger under ``root``, which ``fovea publish`` reports.
    """

    def decide(rgb, n, res, labels):
        frames = np.frombuffer(rgb, dtype=np.uint8).reshape((n, res, res, 3))
        if with_labels:
            result = policy(frames, {k: np.asarray(v) for k, v in labels.items()})
        else:
            result = policy(frames)
        scores = None
        if isinstance(result, tuple):
            if len(result) != 2:
                raise FoveaError("a policy returns actions, or (actions, scores)")
            result, scores = result
        actions = np.asarray(result)
        if actions.ndim == 0:
            actions = actions.reshape(1)
        if not np.issubdtype(actions.dtype, np.integer) or actions.ndim != 1:
            raise FoveaError(
                f"the policy returned {actions.dtype} of shape {actions.shape}: "
                f"expected {n} integer actions")
        if scores is not None:
            scores = np.asarray(scores, dtype=np.float64).reshape((len(actions), -1)).tolist()
        return actions.tolist(), scores

    return _fovea.evaluate(decide, pipeline, out, root, stage, name, _settings(overrides),
                           bool(with_labels))
