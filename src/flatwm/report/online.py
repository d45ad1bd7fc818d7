"""An online study's arms against radius 0: each SAM radius (and target) of an agent against the
same agent at radius 0 on the same task, paired by seed, on the final return, the area under the
learning curve, and both at equal compute; the mechanism's measures SAM is claimed to lower;
Fisher's combination over tasks; Holm and Benjamini-Hochberg over every test of the section,
Fisher's included; and the smallest difference the seeds could detect, unadjusted and under Holm,
beside the paper's claimed improvements.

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

from flatwm.report.load import RunError, RunRecord
from flatwm.report.sections import DIAGNOSTICS, VALUE_MEASURES, kept_diagnostics, read_diagnosis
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


def _paired(values: list[tuple[float, float]], higher_is_better: bool) -> dict[str, Any]:
    """The paired test of (arm, radius 0) pairs, one-tailed in the paper's direction (the arm higher,
    or lower where ``higher_is_better`` is false), two-tailed beside it, and the smallest detectable
    difference; empty for fewer than two pairs."""
    values = [(a, b) for a, b in values if math.isfinite(a) and math.isfinite(b)]
    if len(values) < 2:
        return {"seeds": len(values)}
    a, b = np.array([v[0] for v in values]), np.array([v[1] for v in values])
    t, p_one = paired_t_test(a, b) if higher_is_better else paired_t_test(b, a)
    return {
        "seeds": len(values),
        "treated": float(a.mean()),
        "control": float(b.mean()),
        "difference": float((a - b).mean()),
        "rel": float((a - b).mean() / abs(b.mean())) if b.mean() else math.nan,
        "t": t,
        "p_one": p_one,
        "p_two": two_tailed(t, p_one),
        "mde": smallest_detectable_difference(a - b),
        "differences": (a - b).tolist(),
    }


def _arm_pairs(records: list[RunRecord]) -> list[tuple[str, Arm, list[RunRecord], list[tuple[RunRecord, RunRecord]]]]:
    """Per task and arm with radius > 0 whose agent ran at radius 0 there: the task's runs and the
    (arm, radius 0) runs paired by seed."""
    by_task: dict[str, dict[Arm, list[RunRecord]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        by_task[r.task][arm_of(r)].append(r)
    out = []
    for task, arms in sorted(by_task.items()):
        for arm, runs in sorted(arms.items()):
            base_arm = (arm[0], "", 0.0)
            if arm[2] == 0 or base_arm not in arms:
                continue
            for group in (runs, arms[base_arm]):
                seeds = [r.seed for r in group]
                if len(set(seeds)) < len(seeds):
                    twice = sorted({str(r.run_dir) for r in group if seeds.count(r.seed) > 1})
                    raise ValueError(
                        f"{task} {arm_label(arm_of(group[0]))}: several runs share a seed "
                        f"({', '.join(twice)}); pass one run per seed and arm"
                    )
            base = {r.seed: r for r in arms[base_arm]}
            pairs = [(r, base[r.seed]) for r in sorted(runs, key=lambda r: r.seed) if r.seed in base]
            out.append((task, arm, [r for rs in arms.values() for r in rs], pairs))
    return out


def return_rows(records: list[RunRecord], sam_cost: float | None = None) -> list[dict[str, Any]]:
    """One row per (task, arm with radius > 0, metric of ``METRICS``): the paired test against
    radius 0 (H1: the arm's return is higher) and its smallest detectable difference."""
    out = []
    for task, arm, task_runs, pairs in _arm_pairs(records):
        steps = common_steps(task_runs)
        if not steps:
            continue
        last = steps[-1]
        runs, base_runs = [a for a, _ in pairs], [b for _, b in pairs]
        cost = sam_cost if sam_cost is not None else seconds_per_step(runs) / seconds_per_step(base_runs)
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
                    (auc_at_compute(a, steps, cost, lo, hi), auc_at_compute(b, steps, 1.0, lo, hi)) for a, b in pairs
                ]
            row = {
                "task": task,
                "arm": arm_label(arm),
                "rho": arm[2],
                "metric": metric,
                "step": last,
                "cost": cost if metric in EQUAL_COMPUTE else math.nan,
            }
            out.append(row | _paired(values, higher_is_better=True))
    return out


def value_step(runs: list[RunRecord]) -> int | None:
    """The last evaluation step at which every run has value errors."""
    steps = [{int(v["step"]) for v in r.value_errors} for r in runs]
    common = set.intersection(*steps) if steps else set()
    return max(common) if common else None


def mechanism(r: RunRecord, at_step: int | None) -> dict[str, tuple[float, int | None]]:
    """The run's measures of what SAM is claimed to improve, all lower-is-better, each with the step
    it was measured at: the value errors at evaluation step ``at_step`` (mean over its episodes),
    and from each diagnosis (``flatwm diagnose``: the end's ``diagnostics.json``, a kept
    checkpoint's ``diagnostics_<step>.json``) per split lambda_max and R1 at each radius > 0
    (flatness), and on the held-out splits the consistency loss and the open-loop latent error at
    the longest horizon (generalisation). Not tested, as no claim of SAM's says they are lower: R1 at
    radius 0 (the squared gradient norm) and the train split's loss and open-loop error (fit).
    Unreadable diagnoses are left out (the Hessian section names them)."""
    out: dict[str, tuple[float, int | None]] = {}
    for key, name, _ in VALUE_MEASURES:
        errors = [v[key] for v in r.value_errors if int(v["step"]) == at_step and key in v]
        if errors:
            out[f"{name} @{at_step}"] = float(np.mean(errors)), at_step
    for name in [*kept_diagnostics([r]), DIAGNOSTICS]:
        path = r.run_dir / name
        if not path.exists():
            continue
        try:
            d = read_diagnosis(path)
        except RunError:
            continue
        at, step = (
            "end" if name == DIAGNOSTICS else name.removeprefix("diagnostics_").removesuffix(".json"),
            d.get("step"),
        )
        for split, m in sorted(d.get("splits", {}).items()):
            held_out = split != "train"
            # a diagnosis from before a measure was added lacks it
            if held_out and "loss" in m:
                out[f"{split} consistency loss @{at}"] = m["loss"], step
            if "lambda_max" in m:
                out[f"{split} lambda_max @{at}"] = m["lambda_max"], step
            for radius, v in sorted(m.get("r1", {}).items(), key=lambda kv: float(kv[0])):
                if float(radius) > 0:
                    out[f"{split} R1 r={radius} @{at}"] = v, step
            if held_out and (latent := m.get("open_loop", {}).get("latent")):
                out[f"{split} open-loop k={len(latent)} @{at}"] = latent[-1], step
    return out


def mechanism_rows(records: list[RunRecord]) -> list[dict[str, Any]]:
    """One row per (task, arm with radius > 0, measure of :func:`mechanism` that both runs of a pair
    have): the paired test against radius 0, H1: the arm's is lower (the paper's claims: smaller
    value error, flatter and more accurate dynamics)."""
    out = []
    for task, arm, task_runs, pairs in _arm_pairs(records):
        at_step = value_step(task_runs)
        measured = [(mechanism(a, at_step), mechanism(b, at_step)) for a, b in pairs]
        names = list(dict.fromkeys(k for ma, mb in measured for k in ma if k in mb))
        for name in names:
            # a pair is measured at one step (an unfinished run's last diagnosis is not compared with an end)
            both = [(ma[name], mb[name]) for ma, mb in measured if name in ma and name in mb]
            values = [(a, b) for (a, at_a), (b, at_b) in both if at_a == at_b]
            row = {"task": task, "arm": arm_label(arm), "rho": arm[2], "measure": name}
            out.append(row | _paired(values, higher_is_better=False))
    return out


def rows(records: list[RunRecord], sam_cost: float | None = None) -> list[dict[str, Any]]:
    """The section's tests: :func:`return_rows`, :func:`mechanism_rows`, then :func:`fisher_rows`
    of the returns, each with its p in ``p_family`` (a paired test's two-tailed p; Fisher's combined
    p, one-tailed like the p it combines) adjusted by Holm and Benjamini-Hochberg over all of them:
    one family, every test the section reports."""
    tests = return_rows(records, sam_cost) + mechanism_rows(records)
    out = tests + fisher_rows(tests)
    for r in out:
        if "p_two" in r or "chi2" in r:
            r["p_family"] = r["p"] if "chi2" in r else r["p_two"]
    adjust_family(out, "p_family")
    m = sum("p_family" in r for r in out)
    for r in out:
        if "p_two" in r:  # the MDE at Holm's first step: two-tailed at 0.05 / m, one tail at 0.025 / m
            r["mde_family"] = smallest_detectable_difference(r["differences"], alpha=0.025 / m)
    return out


def fisher_rows(rows_: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (arm, return metric) tested on two tasks or more, Fisher's combination of the tasks'
    one-tailed p (the paper's)."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows_:
        if "metric" in r and "p_one" in r and not math.isnan(r["t"]):
            groups[(r["arm"], r["metric"])].append(r)
    out = []
    for (arm, metric), rs in sorted(groups.items()):
        if len(rs) < 2:  # over one task it is that task's test again, counted twice in the family
            continue
        x, p = fisher_combined([r["p_one"] for r in rs])
        out.append({"arm": arm, "fisher": metric, "tasks": len(rs), "chi2": x, "p": p})
    return out


def _fmt(x: float, digits: int = 3) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}g}"


def _cells(r: dict[str, Any], value: str, difference: str) -> str:
    """A test's cells from seeds on, each value with ``value``'s format, the difference with ``difference``'s."""
    if "p_two" not in r:
        return f"{r['seeds']} | - | - | - | - | - | - |"
    rel_mde = r["mde"] / abs(r["control"]) if r["control"] else math.nan
    return (
        f"{r['seeds']} | {value.format(r['treated'])} | {value.format(r['control'])} | "
        f"{difference.format(r['difference'])} ({100 * r['rel']:+.1f}%) | {_fmt(r['p_one'], 2)} | "
        f"{_fmt(r['p_two'], 2)} [{_fmt(r['p_family_holm'], 2)}; {_fmt(r['p_family_bh'], 2)}] | "
        f"{value.format(r['mde'])} ({100 * rel_mde:.0f}%) |"
    )


def section(records: list[RunRecord], out: Path | None, paper_gains: list[float], sam_cost: float | None = None) -> str:
    """The markdown section (empty when no task has an arm beside radius 0) and its figure."""
    table = rows(records, sam_cost)
    if not table:
        return ""
    family = [r for r in table if "p_family" in r]
    tested = [r for r in family if "p_two" in r]
    fisher = [r for r in table if "chi2" in r]
    counts = [sum(r[k] < 0.05 for r in family) for k in ("p_family", "p_family_bh", "p_family_holm")]
    returns, measures = [r for r in table if "metric" in r], [r for r in table if "measure" in r]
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
        + ". rel: the mean paired difference over radius 0's mean. p (one-tailed): the paired t-test in the "
        "paper's direction (returns: H1 the arm is higher; the mechanism's measures: H1 the arm is lower); "
        "two-tailed p beside it, adjusted by Holm and by Benjamini-Hochberg over every test of this section "
        "(returns, mechanism and Fisher's combinations: one family). MDE: the smallest true difference a "
        "one-tailed paired t-test at 5% detects with 80% power, given the observed paired spread (taken as the "
        "true one: approximate with few seeds).",
        "",
        f"{len(family)} tests ({sum('metric' in r for r in tested)} of returns, "
        f"{sum('measure' in r for r in tested)} of the mechanism, {len(fisher)} Fisher combinations): "
        f"{counts[0]} with p < 0.05 (paired tests two-tailed), {counts[1]} survive BH, {counts[2]} survive Holm.",
        "",
        "| task | arm | metric | step | seeds | arm | radius 0 | difference (rel) | p one-tailed | p two-tailed [Holm; BH] | MDE (rel) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in returns:
        step = f"{r['step']}" + (f" (cost {r['cost']:.2f})" if math.isfinite(r["cost"]) else "")
        lines.append(f"| {r['task']} | {r['arm']} | {r['metric']} | {step} | " + _cells(r, "{:.1f}", "{:+.1f}"))
    if measures:
        lines += [
            "",
            "**The mechanism**, lower is the paper's direction for each (H1: the arm's is lower). *value error, bias "
            "removed @N*: the mean over evaluation episodes at step N (the last every run of the task reached) of "
            "mean abs(e - mean e) along the episode, e = V-hat(s_t) - G_t; *abs(V - V-hat) @N*: at each episode's "
            "first state. From `flatwm diagnose`, per split and diagnosed checkpoint (@S: the kept "
            "checkpoint_S; @end: the last, paired only where both runs' diagnoses are at one step): *consistency loss* the split's whole loss, *lambda_max* its top "
            "Hessian eigenvalue, *R1 r=x* its first-order sharpness at radius x (the same radii for every arm), "
            "*open-loop k=K* the latent error K steps ahead (the tables below define each).",
            "",
            "| task | arm | measure | seeds | arm | radius 0 | difference (rel) | p one-tailed | p two-tailed [Holm; BH] | MDE (rel) |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in measures:
            lines.append(f"| {r['task']} | {r['arm']} | {r['measure']} | " + _cells(r, "{:.4g}", "{:+.3g}"))
    if fisher:
        lines += [
            "",
            "Fisher's combination of the one-tailed p over tasks, per arm and metric (the paper's; its p adjusted "
            "in the section's family):",
            "",
        ]
        lines += ["| arm | metric | tasks | X² | p [Holm; BH] |", "|---|---|---|---|---|"]
        lines += [
            f"| {f['arm']} | {f['fisher']} | {f['tasks']} | {f['chi2']:.2f} | {_fmt(f['p'], 2)} "
            f"[{_fmt(f['p_family_holm'], 2)}; {_fmt(f['p_family_bh'], 2)}] |"
            for f in fisher
        ]
    finals = [r for r in tested if r.get("metric") == "final" and r["control"]]
    if finals or paper_gains:
        power = "**Power.** "
        if finals:
            plain = [r["mde"] / abs(r["control"]) for r in finals]
            holm = [r["mde_family"] / abs(r["control"]) for r in finals]
            power += (
                f"These seeds could detect a final-return difference of {100 * min(plain):.0f}% to "
                f"{100 * max(plain):.0f}% of radius 0's mean (80% power, one-tailed 5%), and under Holm over the "
                f"{len(family)} tests (its first step: p < 0.05 / {len(family)}) one of {100 * min(holm):.0f}% to "
                f"{100 * max(holm):.0f}%. "
            )
        if paper_gains:
            power += (
                f"The paper's claimed improvements of the final return (its DMC table: TD-MPC2 + SAM over TD-MPC2 "
                f"on humanoid and dog tasks after 2M steps, not these tasks or budgets) are "
                f"{100 * min(paper_gains):+.0f}% to {100 * max(paper_gains):+.0f}% "
                f"(mean {100 * float(np.mean(paper_gains)):+.0f}%)"
                + (
                    ": a claimed gain below the detectable difference is one these runs cannot confirm or rule out."
                    if finals
                    else "."
                )
            )
        lines += ["", power.strip()]
    if out is not None:
        try:
            from flatwm.report.plots import learning_curves

            path = learning_curves(records, out / "arm_curves.png", arm_of, arm_label, every_seed=True)
            lines += ["", f"![every seed's learning curve per arm]({path.name})"]
        except ImportError:
            pass
    return "\n".join(lines) + "\n"
