"""Does a conclusion depend on the batch size? The batch-256 cell (``spec-batch-256.yaml``) beside
the same cell of the batch-64 study (walker-run, random-action data, 3,000 updates): per radius and
quantity, the change against radius 0 at each batch size (the mean paired difference over the
radius-0 mean; two-tailed paired t-test p), and the radius-0 level itself; then the held-out
consistency loss read at equal updates, at equal fit (each run of a seed pair where its training
consistency loss first reached the worse of the pair's two final training losses, interpolated
linearly between the logged updates) and against radius 0 stopped at its lowest logged held-out
loss; and where radius 0's held-out loss was lowest.

    python docs/results/offline-mechanism/batch_size.py \\
        docs/results/offline-mechanism/runs/offline-walker-3000 docs/results/offline-mechanism/runs/offline-batch-256

Reads each run's ``final.json`` and ``offline.csv`` with the standard library (not flatwm's report
code, which computes the same comparisons: its ``comparisons.csv``); scipy tests.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from scipy import stats

QUANTITIES = (
    "heldout_lambda_max",
    "heldout_consistency",
    "heldout_latent_16",
    "train_consistency",
    "heldout_value_centred_mae",
)
RADII = (1.25e-3, 1e-2)
TRAIN, HELD = "train_consistency", "heldout_consistency"


def load(root: Path) -> dict[float, dict[int, dict]]:
    """rho -> seed -> the last row of the random-data walker-run runs below ``root``."""
    out: dict[float, dict[int, dict]] = {}
    for f in sorted(root.rglob("final.json")):
        final = json.loads(f.read_text())
        if Path(final["dataset"]).stem != "random" or final["task"] != "dmc/walker-run":
            continue
        row = {k: float(v) for k, v in final["last"].items() if v not in ("", None)}
        row["batch"] = json.loads((f.parent / "config.json").read_text())["batch_size"]
        lines = (f.parent / "offline.csv").read_text().splitlines()
        header = lines[0].split(",")
        logged = [dict(zip(header, line.split(","))) for line in lines[1:]]
        row["curve"] = {k: np.array([float(r[k]) for r in logged]) for k in ("update", TRAIN, HELD)}
        out.setdefault(float(final["sam"]["rho"]), {})[int(final["seed"])] = row
    return out


def relative_change(x: np.ndarray, x0: np.ndarray) -> str:
    """The mean paired difference over the radius-0 mean, and the two-tailed paired t-test's p."""
    return f"{100 * (x - x0).mean() / abs(x0.mean()):+.1f}% (p = {stats.ttest_rel(x, x0).pvalue:.2g}"


def change(runs: dict[float, dict[int, dict]], rho: float, key: str) -> str:
    base, arm = runs.get(0.0, {}), runs.get(rho, {})
    seeds = sorted(set(base) & set(arm))
    if len(seeds) < 2:
        return "-"
    x, x0 = np.array([arm[s][key] for s in seeds]), np.array([base[s][key] for s in seeds])
    return relative_change(x, x0) + ")"


def first_reach(curve: dict[str, np.ndarray], level: float) -> float:
    """The first update (interpolated) where the training loss is at or below ``level``."""
    u, v = curve["update"], curve[TRAIN]
    i = int(np.argmax(v <= level))
    if v[i] > level:
        return float("nan")
    if i == 0 or v[i - 1] == v[i]:
        return float(u[i])
    return float(u[i - 1] + (v[i - 1] - level) / (v[i - 1] - v[i]) * (u[i] - u[i - 1]))


def lowest_update(curve: dict[str, np.ndarray]) -> float:
    """The logged update where the held-out loss was lowest."""
    return float(curve["update"][int(np.argmin(curve[HELD]))])


def held_at(curve: dict[str, np.ndarray], update: float) -> float:
    return float(np.interp(update, curve["update"], curve[HELD]))


def read_points(arm: dict, base: dict, comparison: str) -> tuple[float, float]:
    """(u in the radius's run, u in radius 0's run) of one seed pair."""
    a, b = arm["curve"], base["curve"]
    last = float(a["update"][-1])
    if comparison == "equal updates":
        return last, last
    if comparison == "equal fit":
        level = max(float(a[TRAIN][-1]), float(b[TRAIN][-1]))
        return first_reach(a, level), first_reach(b, level)
    return last, lowest_update(b)  # radius 0 early-stopped


def compared(runs: dict[float, dict[int, dict]], rho: float, comparison: str) -> str:
    base, arm = runs[0.0], runs.get(rho, {})
    seeds = sorted(set(base) & set(arm))
    points = [read_points(arm[s], base[s], comparison) for s in seeds]
    x = np.array([held_at(arm[s]["curve"], u) for s, (u, _) in zip(seeds, points)])
    x0 = np.array([held_at(base[s]["curve"], u0) for s, (_, u0) in zip(seeds, points)])
    where = "/".join(f"{u0:.0f}" for _, u0 in points)
    return relative_change(x, x0) + f"; radius 0 at {where})"


def main() -> int:
    studies = [load(Path(p)) for p in sys.argv[1:3]]
    if len(studies) != 2 or not all(0.0 in s for s in studies):
        print("usage: batch_size.py BATCH_64_RUNS BATCH_256_RUNS (each with radius-0 walker-run random runs)")
        return 1
    batches = [int(next(iter(s[0.0].values()))["batch"]) for s in studies]
    head = " | ".join(f"batch {b}" for b in batches)
    print(f"| quantity | radius 0, batch {batches[0]} | radius 0, batch {batches[1]} | rho | {head} |")
    print("|---|---|---|---|---|---|")
    for key in QUANTITIES:
        levels = [f"{np.mean([r[key] for r in s[0.0].values()]):.4g}" for s in studies]
        for rho in RADII:
            cells = " | ".join(change(s, rho, key) for s in studies)
            print(f"| {key} | {levels[0]} | {levels[1]} | {rho:g} | {cells} |")
    print()
    print(f"| held-out consistency, read at | rho | {head} |")
    print("|---|---|---|---|")
    for comparison in ("equal updates", "equal fit", "radius 0 early-stopped"):
        for rho in RADII:
            cells = " | ".join(compared(s, rho, comparison) for s in studies)
            print(f"| {comparison} | {rho:g} | {cells} |")
    print()
    print(f"| radius 0 | {head} |")
    print("|---|---|---|")
    lowest = [", ".join(f"{lowest_update(r['curve']):.0f}" for _, r in sorted(s[0.0].items())) for s in studies]
    above = [
        f"{100 * np.mean([r['curve'][HELD][-1] / r['curve'][HELD].min() - 1 for r in s[0.0].values()]):+.1f}%"
        for s in studies
    ]
    print(f"| held-out loss lowest at update (seeds 1, 2, 3) | {' | '.join(lowest)} |")
    print(f"| last held-out loss above its lowest (mean over seeds) | {' | '.join(above)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
