"""An online study's arms against radius 0: each SAM radius (and target) of an agent against the
same agent at radius 0 on the same task, paired by seed, on the final return, the area under the
learning curve, and both at equal compute; Fisher's combination over tasks, Holm and
Benjamini-Hochberg over every test of the section, and the smallest difference the seeds could
detect beside the paper's claimed improvements.

Definitions (printed with the section):
- an arm is (agent, SAM target, radius); radius 0 is the agent without SAM;
- the evaluation steps of a task are those every run of it reached; *final*: the return at the last
  of them; *AUC*: the mean return over them (trapezoids over the steps, divided by their span);
- *equal compute*: a SAM step (act and update) costs ``cost`` plain ones, so the arm at step s has
  spent the compute of s x cost plain steps. *final_equal_compute*: the arm's return at step N / cost
  (interpolated between its evaluations) against radius 0's at N, the last common step;
  *auc_equal_compute*: each run's mean return over the window of compute both spent on the common
  steps, [first x max(1, cost), N x min(1, cost)] in plain steps, each curve linear between its
  evaluations as a function of its own compute;
- the relative difference is the mean paired difference over radius 0's mean.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from flatwm.report.load import RunRecord
from flatwm.report.stats import (
    adjust_family,
    fisher_combined,
    paired_t_test,
    smallest_detectable_difference,
    two_tailed,
)

METRICS = ("final", "auc", "final_equal_compute", "auc_equal_compute")
EQUAL_COMPUTE = ("final_equal_compute", "auc_equal_compute")

Arm = tuple[str, str, float]  # agent, SAM target, radius


def arm_of(r: RunRecord) -> Arm:
    rho = float(r.sam.get("rho") or 0.0)
    return r.agent, str(r.sam.get("target", "")) if rho else "", rho


def arm_label(arm: Arm) -> str:
    agent, target, rho = arm
    return agent if rho == 0 else f"{agent}_sam[{target}] rho={rho:g}"


def common_steps(runs: list[RunRecord]) -> list[int]:
    return sorted(set.intersection(*(set(r.evals) for r in runs))) if runs else []


def auc(r: RunRecord, steps: list[int]) -> float:
    if len(steps) < 2:
        return math.nan
    y = np.array([r.evals[s] for s in steps], dtype=float)
    x = np.array(steps, dtype=float)
    return float(np.sum((y[1:] + y[:-1]) / 2 * np.diff(x)) / (x[-1] - x[0]))


def auc_at_compute(r: RunRecord, steps: list[int], cost: float, lo: float, hi: float) -> float:
    """The mean over compute [lo, hi] (in plain steps) of r's return at compute c, its return at step
    c / cost, linear between its evaluations at ``steps``: exact trapezoids over the curve's kinks."""
    x = np.array(steps, dtype=float) * cost
    if not (len(x) >= 2 and x[0] <= lo < hi <= x[-1]):
        return math.nan
    grid = np.unique(np.concatenate([[lo, hi], x[(x > lo) & (x < hi)]]))
    y = np.interp(grid, x, [r.evals[s] for s in steps])
    return float(np.sum((y[1:] + y[:-1]) / 2 * np.diff(grid)) / (hi - lo))


def return_at(r: RunRecord, step: float) -> float:
    """The evaluation return at ``step``, interpolated between the run's evaluations."""
    x = sorted(r.evals)
    if not x or not x[0] <= step <= x[-1]:
        return math.nan
    return float(np.interp(step, x, [r.evals[s] for s in x]))


def seconds_per_step(runs: list[RunRecord]) -> float:
    """The median over runs of their whole wall time per step (acting, updates, evaluation)."""
    speeds = [r.steps_per_second for r in runs if r.steps_per_second]
    return float(np.median([1 / s for s in speeds])) if speeds else math.nan


def rows(records: list[RunRecord], sam_cost: float | None = None) -> list[dict[str, Any]]:
    """One row per (task, arm with radius > 0, metric): the paired test against radius 0, its
    smallest detectable difference, the two-tailed p adjusted over every row."""
    by_task: dict[str, dict[Arm, list[RunRecord]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        by_task[r.task][arm_of(r)].append(r)
    out = []
    for task, arms in sorted(by_task.items()):
        steps = common_steps([r for runs in arms.values() for r in runs])
        if not steps:
            continue
        last = steps[-1]
        for arm, runs in sorted(arms.items()):
            base_arm = (arm[0], "", 0.0)
            if arm[2] == 0 or base_arm not in arms:
                continue
            base = {r.seed: r for r in arms[base_arm]}
            pairs = [(r, base[r.seed]) for r in sorted(runs, key=lambda r: r.seed) if r.seed in base]
            cost = sam_cost if sam_cost is not None else seconds_per_step(runs) / seconds_per_step(arms[base_arm])
            for metric in METRICS:
                if metric == "final":
                    values = [(a.evals[last], b.evals[last]) for a, b in pairs]
                elif metric == "auc":
                    values = [(auc(a, steps), auc(b, steps)) for a, b in pairs]
                elif not cost > 0:
                    values = []
                elif metric == "final_equal_compute":
                    values = [(return_at(a, last / cost), b.evals[last]) for a, b in pairs]
                else:
                    lo, hi = steps[0] * max(1.0, cost), last * min(1.0, cost)
                    values = [
                        (auc_at_compute(a, steps, cost, lo, hi), auc_at_compute(b, steps, 1.0, lo, hi))
                        for a, b in pairs
                    ]
                values = [(a, b) for a, b in values if math.isfinite(a) and math.isfinite(b)]
                row: dict[str, Any] = {
                    "task": task,
                    "arm": arm_label(arm),
                    "rho": arm[2],
                    "metric": metric,
                    "step": last,
                    "cost": cost if metric in EQUAL_COMPUTE else math.nan,
                    "seeds": len(values),
                }
                if len(values) >= 2:
                    a, b = np.array([v[0] for v in values]), np.array([v[1] for v in values])
                    t, p_upper = paired_t_test(a, b)
                    row |= {
                        "treated": float(a.mean()),
                        "control": float(b.mean()),
                        "difference": float((a - b).mean()),
                        "rel": float((a - b).mean() / abs(b.mean())) if b.mean() else math.nan,
                        "t": t,
                        "p_one": p_upper,
                        "p_two": two_tailed(t, p_upper),
                        "mde": smallest_detectable_difference(a - b),
                    }
                out.append(row)
    adjust_family(out, "p_two")
    return out


def fisher_rows(rows_: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (arm, metric), Fisher's combination of the tasks' one-tailed p (the paper's)."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows_:
        if "p_one" in r and not math.isnan(r["t"]):
            groups[(r["arm"], r["metric"])].append(r)
    out = []
    for (arm, metric), rs in sorted(groups.items()):
        x, p = fisher_combined([r["p_one"] for r in rs])
        out.append({"arm": arm, "metric": metric, "tasks": len(rs), "chi2": x, "p": p})
    return out


def _fmt(x: float, digits: int = 3) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}g}"


def section(records: list[RunRecord], out: Path | None, paper_gains: list[float], sam_cost: float | None = None) -> str:
    """The markdown section (empty when no task has an arm beside radius 0) and its figure."""
    table = rows(records, sam_cost)
    if not table:
        return ""
    tested = [r for r in table if "p_two" in r]
    counts = [sum(r[k] < 0.05 for r in tested) for k in ("p_two", "p_two_bh", "p_two_holm")]
    lines = [
        "## Each SAM arm against radius 0",
        "",
        "**Definitions.** An arm is (agent, SAM target, radius); each is paired by seed with the same agent at "
        "radius 0 on the same task. The evaluation steps of a task are those every run of it reached. *final*: "
        "the return at the last of them; *auc*: the mean return over them (trapezoids, over their span); "
        "*final_equal_compute*: the arm's return at step N / cost, interpolated between its evaluations, against "
        "radius 0's at N; *auc_equal_compute*: each run's mean return over the compute both spent on those steps, "
        "[first x max(1, cost), N x min(1, cost)] plain steps, the arm's curve read at step c / cost; cost: the "
        "arm's wall time per step over radius 0's "
        + (
            "as given (--sam-cost)"
            if sam_cost is not None
            else "(medians over runs of whole runs' wall time: noisy on a shared machine)"
        )
        + ". rel: the mean paired difference over radius 0's mean. p (one-tailed): the paired t-test against H1: "
        "the arm is higher (the paper's test); two-tailed p beside it, adjusted by Holm and by Benjamini-Hochberg "
        "over every test of this section. MDE: the smallest true difference a one-tailed paired t-test at 5% "
        "detects with 80% power, given the observed paired spread.",
        "",
        f"{len(tested)} tests: {counts[0]} with two-tailed p < 0.05, {counts[1]} survive BH, {counts[2]} survive Holm.",
        "",
        "| task | arm | metric | step | seeds | arm | radius 0 | difference (rel) | p one-tailed | p two-tailed [Holm; BH] | MDE (rel) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in table:
        if "p_two" not in r:
            lines.append(
                f"| {r['task']} | {r['arm']} | {r['metric']} | {r['step']} | {r['seeds']} | - | - | - | - | - | - |"
            )
            continue
        rel_mde = r["mde"] / abs(r["control"]) if r["control"] else math.nan
        step = f"{r['step']}" + (f" (cost {r['cost']:.2f})" if math.isfinite(r["cost"]) else "")
        lines.append(
            f"| {r['task']} | {r['arm']} | {r['metric']} | {step} | {r['seeds']} | {r['treated']:.1f} | "
            f"{r['control']:.1f} | {r['difference']:+.1f} ({100 * r['rel']:+.1f}%) | {_fmt(r['p_one'], 2)} | "
            f"{_fmt(r['p_two'], 2)} [{_fmt(r['p_two_holm'], 2)}; {_fmt(r['p_two_bh'], 2)}] | "
            f"{r['mde']:.1f} ({100 * rel_mde:.0f}%) |"
        )
    fisher = fisher_rows(table)
    if fisher:
        lines += ["", "Fisher's combination of the one-tailed p over tasks, per arm and metric:", ""]
        lines += ["| arm | metric | tasks | X² | p |", "|---|---|---|---|---|"]
        lines += [
            f"| {f['arm']} | {f['metric']} | {f['tasks']} | {f['chi2']:.2f} | {_fmt(f['p'], 2)} |" for f in fisher
        ]
    if paper_gains:
        finals = [r["mde"] / abs(r["control"]) for r in tested if r["metric"] == "final" and r["control"]]
        lines += [
            "",
            f"**Power.** The paper's claimed improvements of the final return (its DMC table: TD-MPC2 + SAM over "
            f"TD-MPC2) are {100 * min(paper_gains):+.0f}% to {100 * max(paper_gains):+.0f}% "
            f"(mean {100 * float(np.mean(paper_gains)):+.0f}%). "
            + (
                f"These seeds could detect a final-return difference of {100 * min(finals):.0f}% to "
                f"{100 * max(finals):.0f}% of radius 0's mean (80% power, one-tailed 5%): a claimed gain below "
                "that is one these runs cannot confirm or rule out."
                if finals
                else ""
            ),
        ]
    if out is not None:
        try:
            from flatwm.report.plots import learning_curves

            path = learning_curves(records, out / "arm_curves.png", arm_of, arm_label, every_seed=True)
            lines += ["", f"![every seed's learning curve per arm]({path.name})"]
        except ImportError:
            pass
    return "\n".join(lines) + "\n"
