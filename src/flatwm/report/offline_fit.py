"""The offline study's comparisons beyond equal updates (:mod:`flatwm.report.offline` makes the
main table): each radius against radius 0 at equal fit, at equal compute and against radius 0
stopped early; a pooled test of each radius over the task-dataset cells; and each quantity's
smallest detectable change.

Runs are ``flatwm.report.offline.OfflineRun`` (duck-typed here, as in :mod:`offline_figures`).
Curves are logged every ``log_freq`` updates; a value between two logged points is interpolated
linearly in the update, so "equal fit" and "equal compute" are only as fine as the log.
"""

from __future__ import annotations

import math
from collections import defaultdict
from typing import Any

import numpy as np

from flatwm.report.stats import (
    adjust_family,
    paired_t_test,
    smallest_detectable_difference,
    two_tailed,
)

TRAIN, HELD = "train_consistency", "heldout_consistency"

COMPARISONS = (
    ("updates", "equal updates: both at the last update"),
    (
        "fit",
        "equal fit: each at the first update where its training consistency loss reached the worse of the two "
        "runs' final training losses",
    ),
    ("compute", "equal compute: radius 0 at its last update N, the radius at update N / sam_cost"),
    (
        "early",
        "against early stopping: the radius at its last update, radius 0 at its lowest logged held-out "
        "consistency loss",
    ),
    ("both_early", "both stopped early: each at its lowest logged held-out consistency loss"),
)

DEFINITIONS = (
    "**How each comparison is read.** Per seed pair (a radius's run and radius 0's run with the same seed) each comparison picks "
    "one update u in each run, and the held-out quantities are read there (interpolated linearly between the "
    "logged updates): " + "; ".join(f"*{name}*: {text}" for name, text in COMPARISONS) + ". The training "
    "consistency loss is measured on the fixed training windows, as the held-out one is on the held-out windows. "
    "Early stopping picks u on the held-out split itself, which flatters whichever run it is applied to (a "
    "practitioner would pick on a validation split); *both early* applies the same flattery to both. Each "
    "percentage is the mean paired difference over radius 0's mean at its u; p is the two-tailed paired t-test, "
    "with Holm's and Benjamini-Hochberg's adjustments over every test of this section (its own family, beside "
    "the main table's)."
)


def curve(run: Any, column: str) -> tuple[np.ndarray, np.ndarray]:
    points = [(row["update"], row[column]) for row in run.rows if math.isfinite(row.get(column, math.nan))]
    points.sort()
    return np.array([u for u, _ in points], dtype=float), np.array([v for _, v in points], dtype=float)


def at_update(run: Any, column: str, update: float) -> float:
    """``column`` at ``update``, interpolated between the logged points; NaN outside them."""
    u, v = curve(run, column)
    if len(u) == 0 or not u[0] <= update <= u[-1]:
        return math.nan
    return float(np.interp(update, u, v))


def first_reach(run: Any, level: float, column: str = TRAIN) -> float:
    """The first update (interpolated) at which ``column`` is at or below ``level``; NaN if never."""
    u, v = curve(run, column)
    for i in range(len(u)):
        if v[i] <= level:
            if i == 0 or v[i - 1] == v[i]:
                return float(u[i])
            return float(u[i - 1] + (v[i - 1] - level) / (v[i - 1] - v[i]) * (u[i] - u[i - 1]))
    return math.nan


def lowest(run: Any, column: str = HELD) -> float:
    """The logged update where ``column`` was lowest."""
    u, v = curve(run, column)
    return float(u[int(np.argmin(v))]) if len(u) else math.nan


def chosen_updates(comparison: str, run: Any, base: Any, sam_cost: float) -> tuple[float, float]:
    """(u in the radius's run, u in radius 0's run) for one comparison of one seed pair."""
    n = float(run.updates)
    if comparison == "updates":
        return n, n
    if comparison == "fit":
        level = max(at_update(run, TRAIN, n), at_update(base, TRAIN, n))
        return first_reach(run, level), first_reach(base, level)
    if comparison == "compute":
        return n / sam_cost, n
    if comparison == "early":
        return n, lowest(base)
    if comparison == "both_early":
        return lowest(run), lowest(base)
    raise ValueError(f"unknown comparison {comparison!r}; expected one of {[c for c, _ in COMPARISONS]}")


def _test(pairs: list[tuple[float, float]]) -> dict[str, float]:
    pairs = [(a, b) for a, b in pairs if math.isfinite(a) and math.isfinite(b)]
    if len(pairs) < 2:
        return {"n": len(pairs)}
    treated, control = np.array([a for a, _ in pairs]), np.array([b for _, b in pairs])
    t, p_upper = paired_t_test(treated, control)
    mean0 = abs(float(control.mean()))
    return {
        "n": len(pairs),
        "rel": float((treated - control).mean()) / mean0 if mean0 else math.nan,
        "p_two": two_tailed(t, p_upper),
    }


def _groups(runs: list[Any]) -> dict[Any, dict[float, list[Any]]]:
    groups: dict[Any, dict[float, list[Any]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        groups[r.group][r.rho].append(r)
    return groups


def comparison_rows(runs: list[Any], quantities: list[str], sam_cost: float) -> list[dict[str, Any]]:
    """One row per (group, radius > 0, quantity, comparison), tests adjusted together."""
    out = []
    for group, by_rho in sorted(_groups(runs).items()):
        base = {r.seed: r for r in by_rho.get(0.0, [])}
        for rho, rs in sorted(by_rho.items()):
            if rho == 0:
                continue
            pairs = [(r, base[r.seed]) for r in sorted(rs, key=lambda r: r.seed) if r.seed in base]
            for comparison, _ in COMPARISONS:
                chosen = [chosen_updates(comparison, r, b, sam_cost) for r, b in pairs]
                for q in quantities:
                    values = [(at_update(r, q, ur), at_update(b, q, ub)) for (r, b), (ur, ub) in zip(pairs, chosen)]
                    out.append(
                        {
                            "task": group[0],
                            "dataset": group[1],
                            "target": group[2],
                            "updates": group[3],
                            "rho": rho,
                            "quantity": q,
                            "comparison": comparison,
                            "u_radius": ";".join(f"{u:.0f}" for u, _ in chosen),
                            "u_radius0": ";".join(f"{u:.0f}" for _, u in chosen),
                            **_test(values),
                        }
                    )
    adjust_family(out, "p_two")
    return out


def last_pairs(runs: list[Any], base: dict[int, Any], column: str) -> tuple[np.ndarray, float]:
    """The paired differences of ``column``'s last measurement against radius 0's (``base``, by seed),
    seeds where either is missing left out, and radius 0's |mean| over those seeds (0 if none)."""
    pairs = [(r.last.get(column, math.nan), base[r.seed].last.get(column, math.nan)) for r in runs if r.seed in base]
    pairs = [(a, b) for a, b in pairs if math.isfinite(a) and math.isfinite(b)]
    mean0 = abs(float(np.mean([b for _, b in pairs]))) if pairs else 0.0
    return np.array([a - b for a, b in pairs]), mean0


def pooled_rows(runs: list[Any], quantities: list[str]) -> list[dict[str, Any]]:
    """Per (target, updates, radius > 0, quantity): a one-sample t-test over the task-dataset cells of
    each cell's relative change (its mean paired difference over its radius-0 mean). With cells as a
    random effect and seeds nested in them, in a balanced design this is the mixed model's test of the
    radius effect; on the relative scale because the cells' magnitudes differ tenfold."""
    cells: dict[tuple[str, int, float, str], list[tuple[float, int, int]]] = defaultdict(list)
    for group, by_rho in sorted(_groups(runs).items()):
        base = {r.seed: r for r in by_rho.get(0.0, [])}
        for rho, rs in by_rho.items():
            if rho == 0:
                continue
            for q in quantities:
                d, mean0 = last_pairs(rs, base, q)
                if len(d) >= 2 and mean0:
                    cells[(group[2], group[3], rho, q)].append((float(d.mean()) / mean0, int((d < 0).sum()), len(d)))
    out = []
    for (target, updates, rho, q), values in sorted(cells.items()):
        rel = np.array([v for v, _, _ in values])
        row: dict[str, Any] = {
            "target": target,
            "updates": updates,
            "rho": rho,
            "quantity": q,
            "cells": len(rel),
            "mean_rel": float(rel.mean()),
            "cells_lower": int((rel < 0).sum()),
            "pairs_lower": sum(k for _, k, _ in values),
            "pairs": sum(n for _, _, n in values),
        }
        if len(rel) >= 2:
            t, p_upper = paired_t_test(rel, np.zeros_like(rel))
            row["p_two"] = two_tailed(t, p_upper)
        out.append(row)
    adjust_family(out, "p_two")
    return out


def detectable_rows(runs: list[Any], quantities: list[str]) -> list[dict[str, Any]]:
    """Per (group, quantity): the smallest change the seeds' paired spread could detect (one-tailed
    alpha 0.05, 80% power), relative to the radius-0 mean, as the median and range over radii > 0."""
    out = []
    for group, by_rho in sorted(_groups(runs).items()):
        base = {r.seed: r for r in by_rho.get(0.0, [])}
        for q in quantities:
            rels = []
            for rho, rs in by_rho.items():
                d, mean0 = last_pairs(rs, base, q)
                if rho > 0 and len(d) >= 2 and mean0:
                    rels.append(smallest_detectable_difference(d) / mean0)
            if rels:
                out.append(
                    {
                        "group": group,
                        "quantity": q,
                        "median": float(np.median(rels)),
                        "min": min(rels),
                        "max": max(rels),
                    }
                )
    return out


def _pct(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{100 * x:+.1f}%"


def _p(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{x:.2g}"


def markdown(
    runs: list[Any], compared: list[str], quantities: list[str], labels: dict[str, str], sam_cost: float
) -> tuple[str, dict[str, list[dict[str, Any]]]]:
    """The section's markdown and its rows (``comparisons``, ``pooled``) for the CSVs: ``compared`` (logged
    columns) at each comparison's updates; ``quantities`` (last measurements) pooled and their power."""
    rows = comparison_rows(runs, compared, sam_cost)
    tested = [r for r in rows if "p_two" in r]
    counts = [sum(r[k] < 0.05 for r in tested) for k in ("p_two", "p_two_bh", "p_two_holm")]
    lines = [
        "## At equal fit, at equal compute, and against early stopping",
        "",
        f"sam_cost = {sam_cost:g} (one SAM update's cost in plain updates). "
        + DEFINITIONS
        + f" {len(tested)} tests: {counts[0]} with raw p < 0.05, {counts[1]} survive Benjamini-Hochberg, "
        f"{counts[2]} survive Holm.",
        "",
    ]
    names = [c for c, _ in COMPARISONS]
    for group in sorted({(r["task"], r["dataset"], r["target"], r["updates"]) for r in rows}):
        mine = [r for r in rows if (r["task"], r["dataset"], r["target"], r["updates"]) == group]
        for q in compared:
            lines += [
                f"{group[0]}, `{group[1]}`, SAM on {group[2]}, {group[3]} updates: {labels.get(q, q)}, each cell "
                "the change against radius 0 [two-tailed p; Holm; BH]",
                "",
                "| rho | " + " | ".join(names) + " |",
                "|---|" + "---|" * len(names),
            ]
            for rho in sorted({r["rho"] for r in mine}):
                cells = []
                for c in names:
                    r = next(x for x in mine if x["rho"] == rho and x["comparison"] == c and x["quantity"] == q)
                    cells.append(
                        f"{_pct(r['rel'])} [{_p(r['p_two'])}; {_p(r['p_two_holm'])}; {_p(r['p_two_bh'])}]"
                        if "p_two" in r
                        else "-"
                    )
                lines.append(f"| {rho:g} | " + " | ".join(cells) + " |")
            lines.append("")
        fit = [r for r in mine if r["comparison"] == "fit" and r["quantity"] == compared[0]]
        lines += [
            "Updates where equal fit was read, per seed (the radius's / radius 0's): "
            + "; ".join(f"rho={r['rho']:g}: {r['u_radius']} / {r['u_radius0']}" for r in fit)
            + ".",
            "",
        ]
    pooled = pooled_rows(runs, quantities)
    lines += [
        "## Pooled over the task-dataset cells",
        "",
        "Per budget and radius, a one-sample t-test over the cells of each cell's relative change (the mean "
        "paired difference over its radius-0 mean, at the last update): cells are a random effect with seeds "
        "nested in them, and in this balanced design that is the mixed model's test of the radius effect, with "
        "cells - 1 degrees of freedom. Two-tailed p with Holm and BH over this table. Beside it, how many cells "
        "and how many seed pairs went down.",
        "",
        "| updates | quantity | rho | cells | mean change | p [Holm; BH] | cells lower | seed pairs lower |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in pooled:
        p = f"{_p(r['p_two'])} [{_p(r['p_two_holm'])}; {_p(r['p_two_bh'])}]" if "p_two" in r else "-"
        lines.append(
            f"| {r['updates']} | {labels.get(r['quantity'], r['quantity'])} | {r['rho']:g} | {r['cells']} | "
            f"{_pct(r['mean_rel'])} | {p} | {r['cells_lower']}/{r['cells']} | {r['pairs_lower']}/{r['pairs']} |"
        )
    lines += [
        "",
        "## The smallest change these seeds could detect",
        "",
        "Per group and quantity, from each radius's paired spread against radius 0: the smallest true change a "
        "one-tailed paired t-test at alpha 0.05 detects with 80% power, over radius 0's mean (median over the "
        "radii, and the range).",
        "",
        "| group | quantity | smallest detectable change |",
        "|---|---|---|",
    ]
    for r in detectable_rows(runs, quantities):
        g = r["group"]
        lines.append(
            f"| {g[0]} `{g[1]}` SAM on {g[2]}, {g[3]} updates | {labels.get(r['quantity'], r['quantity'])} | "
            f"{100 * r['median']:.1f}% ({100 * r['min']:.1f} to {100 * r['max']:.1f}) |"
        )
    return "\n".join(lines) + "\n", {"comparisons": rows, "pooled": pooled}
