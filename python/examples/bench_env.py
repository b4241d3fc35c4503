"""Environment steps per second through the Python package against the Rust environment alone
(same build, same actions 0, 1, 2, ... modulo the action count, same threads), for one
environment and a batch, at each resolution. Interleaved rounds; medians.

    python python/examples/bench_env.py [pipelines/quick.yaml] [--res 64 128] [--steps 300]
"""

import argparse
import statistics
import time

import numpy as np

import fovea


def python_single(pipeline, overrides, steps):
    env = fovea.make_env(pipeline, overrides=overrides)
    n = env.action_space.n
    env.reset()
    t0 = time.perf_counter()
    for t in range(steps):
        _, _, term, trunc, _ = env.step(t % n)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def python_vector(pipeline, overrides, n_envs, steps):
    env = fovea.make_vector_env(n_envs, pipeline, overrides=overrides)
    n = env.single_action_space.n
    env.reset()
    t0 = time.perf_counter()
    for t in range(steps):
        env.step(np.full(n_envs, t % n, dtype=np.int64))
    return n_envs * steps / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("pipeline", nargs="?", default="pipelines/quick.yaml")
    ap.add_argument("--res", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--steps", type=int, default=300, help="steps per environment per round")
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print(f"| px | envs | Rust alone, steps/s | through Python, steps/s | Python overhead |")
    print("|---|---|---|---|---|")
    for res in args.res:
        overrides = {"stages.render.resolution": res}
        spec = fovea.make_env(args.pipeline, overrides=overrides).fovea_spec
        for n in (1, args.envs):
            rust, py = [], []
            for _ in range(args.rounds):
                rust.append(spec.rust_steps_per_second(n, args.steps))
                if n == 1:
                    py.append(python_single(args.pipeline, overrides, args.steps))
                else:
                    py.append(python_vector(args.pipeline, overrides, n, args.steps))
            r, p = statistics.median(rust), statistics.median(py)
            print(f"| {res} | {n} | {r:,.0f} | {p:,.0f} | {100 * (r / p - 1):+.1f}% |", flush=True)


if __name__ == "__main__":
    main()
