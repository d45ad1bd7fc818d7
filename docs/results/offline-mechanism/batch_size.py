"""Does a conclusion depend on the batch size? The batch-256 cell (``spec-batch-256.yaml``) beside
the same cell of the batch-64 study (walker-run, random-action data, 3,000 updates): per radius and
quantity, the change against radius 0 at each batch size (the mean paired difference over the
radius-0 mean; two-tailed paired t-test p), and the radius-0 level itself.

    python docs/results/offline-mechanism/batch_size.py \\
        docs/results/offline-mechanism/runs/offline-walker-3000 docs/results/offline-mechanism/runs/offline-batch-256

Reads each run's ``final.json`` with the standard library; scipy tests.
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


def load(root: Path) -> dict[float, dict[int, dict[str, float]]]:
    """rho -> seed -> the last row of the random-data walker-run runs below ``root``."""
    out: dict[float, dict[int, dict[str, float]]] = {}
    for f in sorted(root.rglob("final.json")):
        final = json.loads(f.read_text())
        if Path(final["dataset"]).stem != "random" or final["task"] != "dmc/walker-run":
            continue
        row = {k: float(v) for k, v in final["last"].items() if v not in ("", None)}
        row["batch"] = json.loads((f.parent / "config.json").read_text())["batch_size"]
        out.setdefault(float(final["sam"]["rho"]), {})[int(final["seed"])] = row
    return out


def change(runs: dict[float, dict[int, dict[str, float]]], rho: float, key: str) -> str:
    base, arm = runs.get(0.0, {}), runs.get(rho, {})
    seeds = sorted(set(base) & set(arm))
    if len(seeds) < 2:
        return "-"
    x, x0 = np.array([arm[s][key] for s in seeds]), np.array([base[s][key] for s in seeds])
    return f"{100 * (x - x0).mean() / abs(x0.mean()):+.1f}% (p = {stats.ttest_rel(x, x0).pvalue:.2g})"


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
    return 0


if __name__ == "__main__":
    sys.exit(main())
