"""SAM at the paper's DMC radius beside a rerun of the same configuration, on walker-run.

The 3,000-update runs (`runs/offline-walker-3000`, flatwm at 58e770b, on an AMD EPYC with AVX-512)
repeat the 1,500-update runs (`runs/offline`, flatwm at 0d2b4e6, on the earlier sessions' CPU)
with the same configuration except the budget: the same data, initial weights and batches. The
code between the two revisions computes the same update (the official-code oracle holds both),
but rounds differently (fused CPU kernels, fused Adam) and draws the Q-heads' dropout masks
another way (the same Bernoulli law). This prints, per seed and logged update, the relative
difference of a held-out measure between:

- `rerun`: radius 0 in the two sweeps;
- `sam`: radius 2.5e-5 against radius 0 within one sweep (the 1,500-update one, then the
  3,000-update one).

Run from the repository root: `python docs/results/offline-mechanism/rerun.py [DATASET]`.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

RUNS = Path(__file__).parent / "runs"
COLUMNS = ("heldout_consistency", "heldout_latent_16", "heldout_value_mae")
UPDATES = (250, 500, 1000, 1500)


def load(spec: str, dataset: str) -> dict[tuple[float, int], dict[int, dict[str, str]]]:
    """(radius, seed) -> update -> logged row, for the finished walker-run runs of one sweep."""
    out = {}
    for final in (RUNS / spec / "dmc-walker-run").rglob("final.json"):
        cfg = json.loads((final.parent / "config.json").read_text())
        if cfg["dataset"] != dataset:
            continue
        with (final.parent / "offline.csv").open(newline="") as f:
            rows = {int(float(r["update"])): r for r in csv.DictReader(f)}
        out[(float(cfg["sam"]["rho"]), int(cfg["seed"]))] = rows
    return out


def rel(a: dict[str, str], b: dict[str, str], column: str) -> float:
    return abs(float(a[column]) - float(b[column])) / abs(float(b[column]))


def main() -> None:
    dataset = sys.argv[1] if len(sys.argv) > 1 else "random"
    first, second = load("offline", dataset), load("offline-walker-3000", dataset)
    seeds = sorted(s for (rho, s) in first if rho == 0 and (0.0, s) in second and (2.5e-5, s) in second)
    if not seeds:
        raise SystemExit(f"no seed has radius 0 and 2.5e-5 finished in both sweeps for dataset {dataset!r}")
    print(f"walker-run, dataset {dataset}: relative difference of each held-out measure")
    print("update  seed  measure               rerun     sam(1,500)    sam(3,000)")
    for u in UPDATES:
        for s in seeds:
            for col in COLUMNS:
                rerun = rel(second[(0.0, s)][u], first[(0.0, s)][u], col)
                sam1 = rel(first[(2.5e-5, s)][u], first[(0.0, s)][u], col)
                sam2 = rel(second[(2.5e-5, s)][u], second[(0.0, s)][u], col)
                print(f"{u:6d}  {s:4d}  {col:20s}  {rerun:.2e}  {sam1:.2e}      {sam2:.2e}")
    for col in COLUMNS:
        at = UPDATES[-1]
        rerun = [rel(second[(0.0, s)][at], first[(0.0, s)][at], col) for s in seeds]
        sam = [rel(run[(2.5e-5, s)][at], run[(0.0, s)][at], col) for run in (first, second) for s in seeds]
        print(f"at {at}, {col}: rerun {min(rerun):.1e}-{max(rerun):.1e}, sam {min(sam):.1e}-{max(sam):.1e}")


if __name__ == "__main__":
    main()
