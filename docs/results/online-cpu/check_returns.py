"""The online study's paired return tests, recomputed from the runs' ``eval.csv`` and checked
against ``flatwm report``'s section "Each SAM arm against radius 0".

Independent of flatwm's report code: the standard library reads each run's ``config.json`` and
``eval.csv``, scipy tests. The definitions are the report's: a task's evaluation steps are those
every run of it reached; *final* is the return at the last of them, *auc* the trapezoidal area over
them divided by their span, *final_equal_compute* the arm's return at step N / cost (interpolated)
against radius 0's at N, *auc_equal_compute* each run's mean return over the compute window
[first x max(1, cost), N x min(1, cost)] plain steps (computed here by the change of variables
c = step x cost: the arm's mean over steps [lo / cost, hi / cost], radius 0's over [lo, hi]); pairs by seed; rel is the mean paired difference over radius 0's mean; p
one-tailed against H1: the arm is higher, two-tailed beside it, Holm and Benjamini-Hochberg over
every test.

    python docs/results/online-cpu/check_returns.py RUNS --sam-cost C                  # the table
    python docs/results/online-cpu/check_returns.py RUNS --sam-cost C --report REPORT.md   # and check it
    python docs/results/online-cpu/check_returns.py RUNS --sam-cost C --seeds 2,3,4,5      # seed 1 left out

``--seeds`` keeps only those seeds (the study's tests without seed 1, whose baseline runs chose the
tasks; check them against ``flatwm report`` given only those seeds' run directories).

``--sam-cost`` must be the one the report was made with (``flatwm report --sam-cost``). Exit 1,
naming each difference, where the report's table disagrees beyond its printed rounding.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy import stats

METRICS = ("final", "auc", "final_equal_compute", "auc_equal_compute")


def load(root: Path, seeds: set[int] | None = None) -> dict[str, dict[float, dict[int, dict[int, float]]]]:
    """task -> rho -> seed -> {step: evaluation return}, of ``seeds`` (all where None)."""
    runs: dict[str, dict[float, dict[int, dict[int, float]]]] = defaultdict(lambda: defaultdict(dict))
    for path in sorted(root.rglob("eval.csv")):
        config = json.loads((path.parent / "config.json").read_text())
        if seeds is not None and int(config["seed"]) not in seeds:
            continue
        with path.open() as f:
            evals = {int(r["step"]): float(r["episode_reward"]) for r in csv.DictReader(f)}
        runs[config["task"]][float(config["sam"]["rho"])][int(config["seed"])] = evals
    return runs


def mean_over(curve: dict[int, float], steps: list[int], lo: float, hi: float) -> float:
    """The mean of the curve, linear between its returns at ``steps``, over steps [lo, hi]."""
    x = [lo] + [s for s in steps if lo < s < hi] + [hi]
    return float(np.trapezoid(np.interp(x, steps, [curve[s] for s in steps]), x) / (hi - lo))


def holm(p: list[float]) -> list[float]:
    order = np.argsort(p)
    out, running = np.empty(len(p)), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(p) - rank) * p[i]))
        out[i] = running
    return out.tolist()


def bh(p: list[float]) -> list[float]:
    order = np.argsort(p)[::-1]
    out, running = np.empty(len(p)), 1.0
    for rank, i in zip(range(len(p), 0, -1), order):
        running = min(running, p[i] * len(p) / rank)
        out[i] = running
    return out.tolist()


def tests(root: Path, cost: float, seeds: set[int] | None = None) -> list[dict]:
    rows = []
    for task, arms in sorted(load(root, seeds).items()):
        steps = sorted(set.intersection(*(set(e) for seeds in arms.values() for e in seeds.values())))
        if 0.0 not in arms or not steps:
            continue
        last = steps[-1]
        for rho, seeds in sorted(arms.items()):
            if rho == 0:
                continue
            pairs = [(seeds[s], arms[0.0][s]) for s in sorted(seeds) if s in arms[0.0]]
            for metric in METRICS:
                if metric == "final":
                    values = [(a[last], b[last]) for a, b in pairs]
                elif metric == "auc":
                    values = [(np.trapezoid([a[s] for s in steps], steps) / (last - steps[0]),
                               np.trapezoid([b[s] for s in steps], steps) / (last - steps[0])) for a, b in pairs]  # fmt: skip
                elif metric == "final_equal_compute":
                    values = [
                        (float(np.interp(last / cost, sorted(a), [a[s] for s in sorted(a)])), b[last]) for a, b in pairs
                    ]
                else:
                    lo, hi = steps[0] * max(1.0, cost), last * min(1.0, cost)
                    values = [
                        (mean_over(a, steps, lo / cost, hi / cost), mean_over(b, steps, lo, hi)) for a, b in pairs
                    ]
                x, x0 = np.array(values).T
                t = stats.ttest_rel(x, x0)
                rows.append({
                    "task": task, "rho": rho, "metric": metric, "seeds": len(values), "arm": x.mean(), "r0": x0.mean(),
                    "rel": (x - x0).mean() / abs(x0.mean()) if x0.mean() else math.nan, "p_one": stats.ttest_rel(x, x0, alternative="greater").pvalue,
                    "p_two": t.pvalue,
                })  # fmt: skip
    for key, adjust in (("holm", holm), ("bh", bh)):
        for r, q in zip(rows, adjust([r["p_two"] for r in rows])):
            r[key] = q
    return rows


def table(rows: list[dict]) -> str:
    lines = [
        "| task | rho | metric | seeds | arm | radius 0 | rel | p one-tailed | p two-tailed | Holm | BH |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['rho']:g} | {r['metric']} | {r['seeds']} | {r['arm']:.1f} | {r['r0']:.1f} | "
            f"{100 * r['rel']:+.1f}% | {r['p_one']:.2g} | {r['p_two']:.2g} | {r['holm']:.2g} | {r['bh']:.2g} |"
        )
    return "\n".join(lines) + "\n"


# a row of the report's table: | task | arm | metric | step | seeds | arm | r0 | diff (rel%) | p1 | p2 [holm; bh] | mde |
REPORT_ROW = re.compile(
    r"^\| (\S+) \| \S+ rho=(\S+) \| (\w+) \| [^|]+ \| (\d+) \| (\S+) \| (\S+) \| \S+ \((\S+)%\) \| (\S+) \| "
    r"(\S+) \[(\S+); (\S+)\] \|",
    re.M,
)


def check(rows: list[dict], report: Path) -> list[str]:
    """Each report row against the recomputation, to the report's printed digits."""
    found = {(m[0], float(m[1]), m[2]): m[3:] for m in REPORT_ROW.findall(report.read_text())}
    problems = []
    for r in rows:
        key = (r["task"], r["rho"], r["metric"])
        if key not in found:
            problems.append(f"{key}: not in {report}")
            continue
        seeds, arm, r0, rel, p_one, p_two, holm_, bh_ = found.pop(key)
        mine = (str(r["seeds"]), f"{r['arm']:.1f}", f"{r['r0']:.1f}", f"{100 * r['rel']:+.1f}",
                f"{r['p_one']:.2g}", f"{r['p_two']:.2g}", f"{r['holm']:.2g}", f"{r['bh']:.2g}")  # fmt: skip
        theirs = (seeds, arm, r0, rel, p_one, p_two, holm_, bh_)
        names = ("seeds", "arm", "radius 0", "rel", "p one", "p two", "Holm", "BH")
        # the last printed digit may round either way from numbers equal to float precision
        problems += [
            f"{key} {n}: report {b}, recomputed {a}"
            for n, a, b in zip(names, mine, theirs)
            if a != b and not math.isclose(float(a), float(b), rel_tol=0.02, abs_tol=0.051 if n in ("arm", "radius 0", "rel") else 0)
        ]  # fmt: skip
    problems += [f"{key}: in the report, not in the runs" for key in found]
    return problems


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path, help="the sweep's folder of runs")
    parser.add_argument("--sam-cost", type=float, required=True, help="the report's --sam-cost")
    parser.add_argument("--report", type=Path, help="a report.md to check against the recomputation")
    parser.add_argument("--seeds", default="", help="comma-separated seeds to keep (default: every seed)")
    args = parser.parse_args()
    try:
        seeds = {int(s) for s in args.seeds.split(",")} if args.seeds else None
    except ValueError:
        parser.error(f"--seeds {args.seeds!r}: expected comma-separated integers, e.g. 2,3,4,5")
    if not args.sam_cost > 0:
        parser.error(f"--sam-cost {args.sam_cost}: expected a cost > 0 (one SAM step in plain ones)")
    rows = tests(args.runs, args.sam_cost, seeds)
    if not rows:
        print(f"{args.runs}: no task with a SAM arm beside radius 0", file=sys.stderr)
        return 1
    print(table(rows), end="")
    if args.report:
        problems = check(rows, args.report)
        for p in problems:
            print(p, file=sys.stderr)
        print(f"{len(rows)} tests checked against {args.report}: {len(problems)} mismatches")
        return 1 if problems else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
