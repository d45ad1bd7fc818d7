"""The paper's tables for any set of runs: return per task and method (mean +- SEM across seeds,
at the last evaluation step every run of the task reached), the paper's numbers beside, gains,
and one-tailed paired t-tests (SAM > baseline) with Fisher's combined p."""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np

from flatwm.report.load import RunRecord
from flatwm.report.stats import fisher_combined, paired_t_test, relative_gains, sem

PAPER_TABLES = ("paper_table10_dmc.csv", "paper_table9_humanoidbench.csv")


@dataclass
class Cell:
    task: str
    method: str
    step: int
    mean: float
    sem: float
    seeds: list[int]
    returns: list[float]


def paper_returns() -> dict[tuple[str, str], tuple[float, float]]:
    """(task name without suite, method) -> (mean, SEM) as the paper publishes them."""
    out = {}
    for name in PAPER_TABLES:
        with resources.files("flatwm.report").joinpath("data", name).open(newline="") as f:
            for row in csv.DictReader(f):
                out[(row["task"], row["method"])] = (float(row["mean"]), float(row["sem"]))
    return out


def paper_dmc_gains() -> list[float]:
    """The paper's relative gains of TD-MPC2 + SAM over TD-MPC2 on its DMC tasks (its Table 10)."""
    paper = paper_returns()
    tasks = sorted({t for t, m in paper if m == "tdmpc2_sam" and (t, "tdmpc2") in paper})
    dmc = [t for t in tasks if t.split("-")[0] in ("dog", "humanoid")]
    return [paper[(t, "tdmpc2_sam")][0] / paper[(t, "tdmpc2")][0] - 1 for t in dmc]


def _short(task: str) -> str:
    name = task.partition("/")[2] or task
    return name.removeprefix("h1hand-").removesuffix("-v0")


def returns_table(records: list[RunRecord], step: int | None = None) -> list[Cell]:
    by_task: dict[str, list[RunRecord]] = defaultdict(list)
    for r in records:
        by_task[r.task].append(r)
    cells = []
    for task, runs in sorted(by_task.items()):
        common = set.intersection(*(set(r.evals) for r in runs)) if runs else set()
        if step is not None:
            if step not in common:
                raise ValueError(
                    f"step {step} is not an evaluation step of every run of {task}; common steps: {sorted(common)}"
                )
            at = step
        elif common:
            at = max(common)
        else:
            continue
        # a method run at several radii on a task is one row per radius: radii are never pooled
        radii: dict[str, set[float]] = defaultdict(set)
        for r in runs:
            radii[r.method].add(float(r.sam.get("rho") or 0.0))
        by_method: dict[str, list[RunRecord]] = defaultdict(list)
        for r in runs:
            several = len(radii[r.method]) > 1
            by_method[f"{r.method} rho={float(r.sam.get('rho') or 0.0):g}" if several else r.method].append(r)
        for method, group in sorted(by_method.items()):
            group = sorted(group, key=lambda r: r.seed)
            values = [r.evals[at] for r in group]
            cells.append(Cell(task, method, at, float(np.mean(values)), sem(values), [r.seed for r in group], values))
    return cells


def comparisons(cells: list[Cell], treated: str, control: str) -> dict[str, Any]:
    """Gains and paired t-tests of ``treated`` against ``control`` over the tasks both ran."""
    by = {(c.task, c.method): c for c in cells}
    tasks = sorted({c.task for c in cells if (c.task, treated) in by and (c.task, control) in by})
    tests = {}
    for task in tasks:
        a, b = by[(task, treated)], by[(task, control)]
        seeds = sorted(set(a.seeds) & set(b.seeds))
        if len(seeds) >= 2:
            xa = [a.returns[a.seeds.index(s)] for s in seeds]
            xb = [b.returns[b.seeds.index(s)] for s in seeds]
            t, p = paired_t_test(xa, xb)
            tests[task] = {"t": t, "p": p, "seeds": len(seeds)}
    # a test with every seed tied has no t statistic: it says nothing, so Fisher leaves it out; one
    # won (p = 0, t = +inf) or lost (p = 1, t = -inf) on every seed by the same margin counts alike
    combined = [t for t, v in tests.items() if not math.isnan(v["t"])]
    ps = [tests[t]["p"] for t in combined]
    gains = (
        relative_gains({t: by[(t, treated)].mean for t in tasks}, {t: by[(t, control)].mean for t in tasks})
        if tasks
        else {}
    )
    return {
        "tasks": tasks,
        "tests": tests,
        "fisher": fisher_combined(ps) if ps else None,
        "fisher_tasks": combined,
        "gains": gains,
    }


def _percent(x: float) -> str:
    return "undefined" if math.isnan(x) else f"{100 * x:+.1f}%"


def markdown(cells: list[Cell], comparison: dict[str, Any] | None, treated: str, control: str) -> str:
    paper = paper_returns()
    lines = [
        "| task | method | step | seeds | return (mean ± SEM) | the paper's (2M steps) |",
        "|---|---|---|---|---|---|",
    ]
    for c in cells:
        ref = paper.get((_short(c.task), c.method))
        shown = f"{c.mean:.1f} ± {c.sem:.1f}" if not math.isnan(c.sem) else f"{c.mean:.1f} (one seed: no SEM)"
        lines.append(
            f"| {c.task} | {c.method} | {c.step} | {len(c.seeds)} | {shown} | {f'{ref[0]:.0f} ± {ref[1]:.0f}' if ref else '—'} |"
        )
    split = sorted({c.task for c in cells if c.method.startswith(f"{treated} rho=")})
    if split:
        lines += [
            "",
            f"{treated} ran at several radii on {', '.join(split)}: each radius is a row of its own, so the "
            f"comparison below leaves these tasks out; 'Each SAM arm against radius 0' compares every radius, "
            f'or name one: --treated "{treated} rho=<radius>".',
        ]
    if comparison and comparison["tasks"]:
        g = comparison["gains"]
        undefined = [t for t in comparison["tasks"] if math.isnan(g[f"gain/{t}"])]
        note = (
            f" The relative gain is undefined on {', '.join(undefined)} ({control}'s mean return is 0) and left out of the average."
            if undefined
            else ""
        )
        lines += [
            "",
            f"{treated} against {control} over {len(comparison['tasks'])} task(s): average per-task gain "
            f"{_percent(g['average_per_task_gain'])}, aggregated-return gain {_percent(g['aggregated_return_gain'])}.{note}",
            "",
            "| task | t (paired, one-tailed) | p | seeds |",
            "|---|---|---|---|",
        ]
        for task, v in comparison["tests"].items():
            t = "undefined (every seed tied)" if math.isnan(v["t"]) else f"{v['t']:.2f}"
            lines.append(f"| {task} | {t} | {v['p']:.3f} | {v['seeds']} |")
        if comparison["fisher"]:
            x, p = comparison["fisher"]
            lines.append(
                f"\nFisher's combined p over the {len(comparison['fisher_tasks'])} task(s) with a defined test: "
                f"{p:.4f} (X² = {x:.2f})."
            )
        if not comparison["tests"]:
            lines.append("\nNo task has two or more seeds of both methods: no t-test.")
    return "\n".join(lines) + "\n"
