"""Recomputes a published training-seeds sweep (`fovea publish` of a `training_seed` matrix)
independently of fovea: from each seed's metrics.json (per_scene) and predictions.parquet,
with numpy, scipy and scikit-learn. Usage: check-seeds.py PUBLISHED_FOLDER. Prints JSON
{"checked": n, "bad": [...]} and exits 1 if anything disagrees.

- mean and IQM (scipy.stats.trim_mean(x, 0.25)) over every (seed, scene) run and over seed
  means, exactly;
- each seed's open-loop strict accuracy per held-out episode from predictions.parquet with
  sklearn's accuracy_score, exactly; each seed's McNemar p-value with scipy.stats.binomtest;
- the probability of improvement (per scene, Mann-Whitney U / (n_x n_y) with
  scipy.stats.mannwhitneyu, averaged), exactly;
- the 95% intervals with an independent stratified bootstrap (numpy's own generator, whole
  seeds per policy, one scene draw per replicate shared by the policies): each of fovea's
  interval ends within a tolerance of numpy's (different random draws, so not exact).
"""
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from scipy.stats import binomtest, mannwhitneyu, trim_mean
from sklearn.metrics import accuracy_score

SOURCES = {
    "strict_accuracy": "open_loop_accuracy",
    "centring_error_mm": "centring_error_mm_budget_mean",
    "within_tolerance_fraction": "within_tolerance_fraction",
}
folder = Path(sys.argv[1])
summary = json.loads((folder / "seeds.json").read_text())
runs = summary["runs"]
metrics = [json.loads((folder / "seeds" / r["variant"] / "metrics.json").read_text()) for r in runs]
bad, checked = [], 0


def close(a, b, tol=1e-9):
    return a is not None and b is not None and abs(a - b) <= tol


def check(what, ours, theirs, tol=1e-9):
    global checked
    checked += 1
    if not close(ours, theirs, tol):
        bad.append([what, ours, theirs])


# Each seed's per-episode open-loop accuracy and McNemar tests from its predictions.
for r, m in zip(runs, metrics):
    t = pq.read_table(folder / "seeds" / r["variant"] / "predictions.parquet").to_pandas()
    t = t[t["mode"] == "open_loop"]
    for policy, per in m["per_scene"].items():
        rows = t[t["policy"] == policy]
        for i, (ep, g) in enumerate(sorted(rows.groupby("episode"), key=lambda x: x[0])):
            check(f"{r['variant']} {policy} episode {ep} accuracy",
                  per["open_loop_accuracy"][i], accuracy_score(g["label"], g["action"]))
    for learned, versus in m.get("open_loop_mcnemar", {}).items():
        for base, mc in versus.items():
            a = t[t["policy"] == learned].set_index(["episode", "step"])
            b = t[t["policy"] == base].set_index(["episode", "step"])
            j = a.join(b, lsuffix="_a", rsuffix="_b", how="inner")
            ra, rb = j["action_a"] == j["label_a"], j["action_b"] == j["label_b"]
            only_a, only_b = int((ra & ~rb).sum()), int((~ra & rb).sum())
            check(f"{r['variant']} {learned}/{base} discordant", mc["only_learned_right"], only_a)
            check(f"{r['variant']} {learned}/{base} discordant'", mc["only_baseline_right"], only_b)
            p = 1.0 if only_a + only_b == 0 else binomtest(min(only_a, only_b), only_a + only_b, 0.5).pvalue
            check(f"{r['variant']} {learned}/{base} p", mc["p_value"], p, 1e-9)

rng = np.random.default_rng(20261222)
REPS = 4000
for key, source in SOURCES.items():
    block = summary["metrics"][key]
    lower = block["orientation"] == "lower_is_better"
    scores = {p: np.array([m["per_scene"][p][source] for m in metrics], dtype=float)
              for p in block["policies"]}
    scene_draws = [rng.integers(0, scores[next(iter(scores))].shape[1], size=scores[next(iter(scores))].shape[1])
                   for _ in range(REPS)]
    for p, s in scores.items():
        agg = block["policies"][p]
        check(f"{key} {p} mean", agg["runs"]["mean"], s.mean())
        check(f"{key} {p} iqm", agg["runs"]["iqm"], trim_mean(s.ravel(), 0.25))
        check(f"{key} {p} iqm of seed means", agg["seed_means"]["iqm"], trim_mean(s.mean(axis=1), 0.25))
        for seed, v in enumerate(s.mean(axis=1)):
            check(f"{key} {p} seed {seed} mean", agg["runs"]["seed_means"][seed], v)
        reps = []
        for d in scene_draws:
            seeds = rng.integers(0, s.shape[0], size=s.shape[0])
            reps.append(trim_mean(s[seeds][:, d].ravel(), 0.25))
        lo, hi = np.percentile(reps, [2.5, 97.5])
        spread = max(float(s.max() - s.min()), 1e-12)
        for end, ours, theirs in [("low", agg["runs"]["iqm_ci"][0], lo), ("high", agg["runs"]["iqm_ci"][1], hi)]:
            check(f"{key} {p} iqm interval {end} (bootstrap)", ours, float(theirs), 0.1 * spread)
    for x, versus in block["probability_of_improvement"].items():
        for y, imp in versus.items():
            sx, sy = scores[x], scores[y]
            per_scene = []
            for c in range(sx.shape[1]):
                a, b = (-sx[:, c], -sy[:, c]) if lower else (sx[:, c], sy[:, c])
                u = mannwhitneyu(a, b, alternative="two-sided", method="asymptotic").statistic
                per_scene.append(u / (len(a) * len(b)))
            check(f"{key} P({x} > {y})", imp["p"], float(np.mean(per_scene)))

print(json.dumps({"checked": checked, "bad": bad}))
sys.exit(1 if bad else 0)
