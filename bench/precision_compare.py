"""Compares two quick.yaml runs that differ only in network.precision (fp32 and bf16): the
DQN's closed-loop accuracy and macro F1 (recomputed from predictions.parquet, with a seeded
95% episode-bootstrap interval, 2000 resamples) and the control metrics with the evaluate
stage's own intervals (metrics.json). Prints a markdown table and whether each run's figure
lies inside the other's interval.

Usage: python bench/precision_compare.py OUT_FP32 OUT_BF16   (each a `fovea run --out` root)
"""
import json
import sys

import numpy as np
import pyarrow.parquet as pq


def f1_macro(labels, chosen, k=4):
    f1 = []
    for a in range(k):
        tp = np.sum((chosen == a) & (labels == a))
        fp = np.sum((chosen == a) & (labels != a))
        fn = np.sum((chosen != a) & (labels == a))
        p = tp / (tp + fp) if tp + fp else 0.0
        r = tp / (tp + fn) if tp + fn else 0.0
        f1.append(2 * p * r / (p + r) if p + r else 0.0)
    return float(np.mean(f1))


def classification(root):
    t = pq.read_table(f"{root}/datasets/quick/evaluate/predictions.parquet").to_pandas()
    t = t[(t["mode"] == "closed_loop") & (t["policy"] == "dqn")]
    eps = sorted(t["episode"].unique())
    by = {e: t[t["episode"] == e] for e in eps}
    def stats(sel):
        d = np.concatenate([by[e]["label"].to_numpy() for e in sel])
        c = np.concatenate([by[e]["action"].to_numpy() for e in sel])
        return float(np.mean(d == c)), f1_macro(d, c)
    point = stats(eps)
    rng = np.random.default_rng(7)
    boots = np.array([stats(rng.choice(eps, size=len(eps), replace=True)) for _ in range(2000)])
    lo, hi = np.percentile(boots, [2.5, 97.5], axis=0)
    return {"accuracy": (point[0], lo[0], hi[0]), "f1_macro": (point[1], lo[1], hi[1])}


def control(root):
    m = json.load(open(f"{root}/datasets/quick/evaluate/metrics.json"))
    c = m["policies"]["dqn"]["control"]
    keys = ["centring_error_mm_mean", "within_tolerance_fraction", "in_view_fraction"]
    return {k: (c[k], *c["ci95"][k]) for k in keys}


def main():
    a, b = sys.argv[1], sys.argv[2]
    rows = {}
    for name, root in (("fp32", a), ("bf16", b)):
        rows[name] = {**classification(root), **control(root)}
    print("| DQN, closed loop | fp32 [95% CI] | bf16 [95% CI] | each inside the other's CI |")
    print("|---|---|---|---|")
    for k in rows["fp32"]:
        f, g = rows["fp32"][k], rows["bf16"][k]
        inside = f[1] <= g[0] <= f[2] and g[1] <= f[0] <= g[2]
        print(f"| {k} | {f[0]:.3f} [{f[1]:.3f}, {f[2]:.3f}] | {g[0]:.3f} [{g[1]:.3f}, {g[2]:.3f}] | {'yes' if inside else 'no'} |")


if __name__ == "__main__":
    main()
