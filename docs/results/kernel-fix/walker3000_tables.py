"""The walker-run 3,000-update re-measurement's tables: the re-trained runs' end-of-training
curvature measured twice on the same weights (``curvature.json`` by the fixed flatwm,
``curvature_biased.json`` by b635f1a; ``rediagnose.py --offline``), beside the published runs'
(trained at 7fdc9c1 and measured through the faulty kernels).

    python docs/results/kernel-fix/walker3000_tables.py \\
        docs/results/offline-mechanism/runs/offline-walker-3000 \\
        docs/results/offline-mechanism/runs/offline-walker-3000-7fdc9c1

Three tables, per dataset and radius (means over seeds):
1. held-out and train lambda_max and held-out R1 at 1e-3 and 1e-2: published, re-trained measured
   the old way (b635f1a), re-trained measured right, and the bias (b635f1a over fixed, on the same
   weights; its range over seeds), each a mean over the seeds all three have;
2. the flattening against radius 0 (mean paired difference over the radius-0 mean; two-tailed
   paired t-test p) of held-out lambda_max: as published, and as the re-trained runs give it measured
   right;
3. how much a training again moves the first-order measures (held-out consistency, 16-step latent
   error, value error; no kernel in them): the largest |re-trained / published - 1| over seeds.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy import stats

Cell = tuple[str, float]  # dataset, rho
CURVATURE = ("heldout_lambda_max", "train_lambda_max", "heldout_r1_0.001", "heldout_r1_0.01")


def load(root: Path, name: str | None) -> dict[Cell, dict[int, dict[str, float]]]:
    """(dataset, rho) -> seed -> final.json's last row, updated by ``name`` (a curvature file) if given."""
    out: dict[Cell, dict[int, dict[str, float]]] = {}
    for f in sorted(root.rglob("final.json")):
        final = json.loads(f.read_text())
        row = {k: float(v) for k, v in final["last"].items() if v not in ("", None)}
        if name is not None:
            if not (f.parent / name).exists():
                continue
            row |= {k: float(v) for k, v in json.loads((f.parent / name).read_text()).items()}
        cell = (Path(final["dataset"]).stem, float(final["sam"]["rho"]))
        out.setdefault(cell, {})[int(final["seed"])] = row
    return out


def mean(runs: dict[int, dict[str, float]], key: str) -> float:
    return float(np.mean([r[key] for r in runs.values()]))


def flattening(runs: dict[Cell, dict[int, dict[str, float]]], cell: Cell, key: str) -> tuple[float, float]:
    base, arm = runs[(cell[0], 0.0)], runs[cell]
    seeds = sorted(set(base) & set(arm))
    x, x0 = np.array([arm[s][key] for s in seeds]), np.array([base[s][key] for s in seeds])
    return float((x - x0).mean() / abs(x0.mean())), float(stats.ttest_rel(x, x0).pvalue)


def main() -> int:
    new_root, old_root = Path(sys.argv[1]), Path(sys.argv[2])
    fixed, biased, published = (
        load(new_root, "curvature.json"),
        load(new_root, "curvature_biased.json"),
        load(old_root, None),
    )
    cells = sorted(set(fixed) & set(biased) & set(published))
    if not cells:
        print(f"no cell has re-trained runs measured both ways under {new_root} and published runs under {old_root}")
        return 1
    print("| data | rho | quantity | published (7fdc9c1) | re-trained, b635f1a | re-trained, fixed | bias per run |")
    print("|---|---|---|---|---|---|---|")
    for cell in cells:
        seeds = sorted(set(fixed[cell]) & set(biased[cell]) & set(published[cell]))  # the same seeds in each column
        for key in CURVATURE:
            bias = [biased[cell][s][key] / fixed[cell][s][key] - 1 for s in seeds]
            columns = [mean({s: runs[cell][s] for s in seeds}, key) for runs in (published, biased, fixed)]
            print(
                f"| {cell[0]} | {cell[1]:g} | {key} | "
                + " | ".join(f"{c:.4g}" for c in columns)
                + f" | {100 * min(bias):+.1f}% to {100 * max(bias):+.1f}% |"
            )
    print()
    print("| data | rho | held-out lambda_max against radius 0, published | re-trained, measured right |")
    print("|---|---|---|---|")
    for cell in cells:
        if cell[1] == 0 or (cell[0], 0.0) not in fixed:
            continue
        (a, pa), (b, pb) = (
            flattening(published, cell, "heldout_lambda_max"),
            flattening(fixed, cell, "heldout_lambda_max"),
        )
        print(f"| {cell[0]} | {cell[1]:g} | {100 * a:+.1f}% (p = {pa:.2g}) | {100 * b:+.1f}% (p = {pb:.2g}) |")
    print()
    keys = ("heldout_consistency", "heldout_latent_16", "heldout_value_mae", "train_consistency")
    print("| data | rho | " + " | ".join(f"{k}: largest change on training again" for k in keys) + " |")
    print("|---|---|" + "---|" * len(keys))
    for cell in cells:
        seeds = sorted(set(fixed[cell]) & set(published[cell]))
        changes = [
            max(abs(fixed[cell][s][k] / published[cell][s][k] - 1) for s in seeds) if seeds else math.nan for k in keys
        ]
        print(f"| {cell[0]} | {cell[1]:g} | " + " | ".join(f"{100 * c:.1f}%" for c in changes) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
