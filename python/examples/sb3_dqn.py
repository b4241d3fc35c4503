"""Stable-Baselines3's DQN("CnnPolicy") on fovea's scene, scored by fovea's own evaluation and
printed beside fovea's DQN (`make sb3`).

Trains for the same environment-step budget as the pipeline's DQN train stage (its episodes
times the scene's steps per episode: 160 x 60 = 9,600 for quick.yaml), in the same training
scenes (`split="train"`, the train stage's seed stream) with the same reward (Eq. 8 in mm and
the stage's lost-marker penalty). SB3's settings follow quick.yaml's `dqn` stage where SB3 has
the same knob (gamma, learning rate, batch, buffer, warm-up, train frequency, gradient clip,
exploration schedule); its network is SB3's NatureCNN, not fovea's Table 1 network. Then
`fovea.evaluate` plays the evaluate stage's held-out scenes and test frames with it (greedy on
its Q-values, scores their softmax, as fovea scores its DQN) and writes metrics.json and
predictions.parquet into --out; `fovea diff` compares them with any other.
"""

import argparse
import json
import os
import sys
import time

import numpy as np
import torch
from stable_baselines3 import DQN

import fovea

ROWS = [
    ("closed loop: centring error, mm (mean)", "control", "centring_error_mm_mean"),
    ("closed loop: within tolerance (fraction)", "control", "within_tolerance_fraction"),
    ("closed loop: in view (fraction)", "control", "in_view_fraction"),
    ("closed loop: episodes lost", "control", "episodes_lost"),
    ("closed loop: accuracy vs oracle", "classification", "accuracy"),
    ("open loop: accuracy vs oracle", "open:classification", "accuracy"),
    ("open loop: F1 (macro)", "open:classification", "f1_macro"),
]


def value(metrics, policy, block, key):
    if block.startswith("open:"):
        b = metrics.get("open_loop", {}).get(policy, {}).get(block[5:])
    else:
        b = metrics.get("policies", {}).get(policy, {}).get(block)
    v = None if b is None else b.get(key)
    return "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("pipeline", nargs="?", default="pipelines/quick.yaml")
    ap.add_argument("--stage", default="dqn", help="fovea's DQN train stage (the step budget)")
    ap.add_argument("--root", default=".", help="output root of the pipeline's run")
    ap.add_argument("--out", default=None, help="default: <root>/reports/<pipeline>-sb3")
    ap.add_argument("--steps", type=int, default=None, help="default: the stage's budget")
    ap.add_argument("--seed", type=int, default=0, help="SB3's own seed (network, exploration)")
    args = ap.parse_args()

    env = fovea.make_env(args.pipeline, split="train", stage=args.stage, lost_marker_penalty=True)
    spec = env.fovea_spec
    budget = spec.episodes * spec.steps_per_episode
    steps = budget if args.steps is None else args.steps
    name = os.path.splitext(os.path.basename(args.pipeline))[0]
    out = args.out or os.path.join(args.root, "reports", f"{name}-sb3")
    torch.set_num_threads(max(1, spec.threads))
    model = DQN(
        "CnnPolicy", env, seed=args.seed, verbose=0, device="cpu",
        gamma=0.5, learning_rate=5e-4, batch_size=64, buffer_size=20_000,
        learning_starts=min(1000, max(steps // 10, 1)), train_freq=2, gradient_steps=1,
        # fovea counts target updates in gradient steps (100, one per 2 env steps); SB3 in env steps.
        target_update_interval=200, max_grad_norm=10.0,
        exploration_fraction=0.3, exploration_initial_eps=1.0, exploration_final_eps=0.05,
        optimize_memory_usage=False,
    )
    t0 = time.time()
    model.learn(total_timesteps=steps)
    train_s = time.time() - t0
    print(f"sb3: trained DQN(\"CnnPolicy\") for {steps} environment steps "
          f"({spec.stage}'s budget: {budget}) in {train_s:.0f} s", file=sys.stderr)

    def policy(frames):
        obs, _ = model.policy.obs_to_tensor(frames)
        with torch.no_grad():
            q = model.q_net(obs)
        return q.argmax(1).cpu().numpy(), torch.softmax(q.double(), 1).cpu().numpy()

    res = fovea.evaluate(policy, pipeline=args.pipeline, out=out, root=args.root, name="sb3_dqn")
    with open(res["metrics"]) as f:
        sb3 = json.load(f)
    theirs_path = os.path.join(args.root, "datasets", sb3["pipeline"], res["stage"], "metrics.json")
    theirs = None
    if os.path.exists(theirs_path):
        with open(theirs_path) as f:
            theirs = json.load(f)
    cols = [("sb3_dqn", sb3, "sb3_dqn")]
    if theirs is not None:
        for p, m in theirs["policies"].items():
            if m.get("kind") in ("dqn", "oracle", "visual_servo"):
                cols.append((p, theirs, p))
    else:
        print(f"(no {theirs_path}: run `make pipeline` for fovea's DQN beside it)", file=sys.stderr)
    print(f"| metric ({sb3['test_scenes']['episodes']} test scenes) | "
          + " | ".join(c[0] for c in cols) + " |")
    print("|---|" + "---|" * len(cols))
    for label, block, key in ROWS:
        print(f"| {label} | " + " | ".join(value(m, p, block, key) for _, m, p in cols) + " |")
    print(f"\nwritten: {res['metrics']}, {res['predictions']}", file=sys.stderr)


if __name__ == "__main__":
    main()
