"""The cpu-mini re-measurement's tables, from the re-trained runs' two diagnoses (``diagnostics.json``
by flatwm 0.2.0, ``diagnostics_biased.json`` by b635f1a, on the same weights) and their returns.

    python docs/results/kernel-fix/cpu_mini_tables.py docs/results/kernel-fix/cpu-mini-retrained

Prints, per task and split, lambda_max per arm (mean ± SEM over seeds) with the fix and with the
fault, the paired one-tailed t-test (H1: SAM flatter) on each, and each run's bias; and the
re-trained runs' final returns beside the published runs'.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy import stats


def runs(root: Path) -> dict[tuple[str, str, int], Path]:
    out = {}
    for f in sorted(root.rglob("diagnostics_biased.json")):
        d = f.parent
        cfg = json.loads((d / "config.json").read_text())
        arm = "tdmpc2_sam" if cfg["sam"]["rho"] else "tdmpc2"
        out[(cfg["task"].split("/")[1], arm, int(cfg["seed"]))] = d
    return out


def sem(x: list[float]) -> float:
    return float(np.std(x, ddof=1) / math.sqrt(len(x)))


def main() -> int:
    root = Path(sys.argv[1])
    found = runs(root)
    tasks = sorted({t for t, _, _ in found})
    print(
        "| task, split | tdmpc2, 0.2.0 | tdmpc2_sam, 0.2.0 | paired t, p (SAM flatter) | tdmpc2, b635f1a | tdmpc2_sam, b635f1a | p, b635f1a | bias per run |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for task in tasks:
        for split in ("train", "common"):
            vals = {}
            seeds = sorted(
                {s for t, a, s in found if t == task and a == "tdmpc2"}
                & {s for t, a, s in found if t == task and a == "tdmpc2_sam"}
            )  # the seeds both arms have (pairs)
            if len(seeds) < 2:
                continue
            for version, name in (("fixed", "diagnostics.json"), ("biased", "diagnostics_biased.json")):
                for arm in ("tdmpc2", "tdmpc2_sam"):
                    vals[(version, arm)] = [
                        json.loads((found[(task, arm, s)] / name).read_text())["splits"][split]["lambda_max"]
                        for s in seeds
                    ]
            cells = []
            for version in ("fixed", "biased"):
                a, b = vals[(version, "tdmpc2")], vals[(version, "tdmpc2_sam")]
                t = stats.ttest_rel(b, a, alternative="less")
                cells.append(
                    (
                        f"{np.mean(a):.3f} ± {sem(a):.3f}",
                        f"{np.mean(b):.3f} ± {sem(b):.3f}",
                        f"t = {t.statistic:.2f}, p = {t.pvalue:.2f}",
                    )
                )
            bias = [
                y / x - 1 for v in ("tdmpc2", "tdmpc2_sam") for x, y in zip(vals[("fixed", v)], vals[("biased", v)])
            ]
            print(
                f"| {task}, `{split}` | {cells[0][0]} | {cells[0][1]} | {cells[0][2]} | {cells[1][0]} | {cells[1][1]} | {cells[1][2].split(', ')[1]} | {100 * min(bias):+.1f}% to {100 * max(bias):+.1f}% |"
            )
    print()
    print("| task | arm | seed | final return, re-trained | R1 at the training radius, 0.2.0 / b635f1a |")
    print("|---|---|---|---|---|")
    for (task, arm, seed), d in sorted(found.items()):
        rows = list(csv.DictReader((d / "eval.csv").open()))
        fixed = (
            json.loads((d / "diagnostics.json").read_text()).get("theorem1", {}).get("r1_at_training_radius", math.nan)
        )
        biased = (
            json.loads((d / "diagnostics_biased.json").read_text())
            .get("theorem1", {})
            .get("r1_at_training_radius", math.nan)
        )
        print(f"| {task} | {arm} | {seed} | {float(rows[-1]['episode_reward']):.1f} | {fixed:.4g} / {biased:.4g} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
