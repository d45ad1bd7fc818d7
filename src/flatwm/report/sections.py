"""The report's study sections, each from run directories alone and each silent when its runs are
not there: return against SAM's radius (the paper's Table 5/6, Figure 5), where SAM is applied
(Table 7), the top Hessian eigenvalue per variant from ``flatwm diagnose`` (Table 8), value error
(Figure 3) and compute overhead (Appendix G). What is missing is said, never filled in."""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from flatwm.report.load import DEFAULT_TARGETS, RunError, RunRecord, parse_file
from flatwm.report.stats import sem


def _paper(name: str) -> list[dict[str, str]]:
    with resources.files("flatwm.report").joinpath("data", name).open(newline="") as f:
        return list(csv.DictReader(f))


def _short(task: str) -> str:
    return (task.partition("/")[2] or task).removeprefix("h1hand-").removesuffix("-v0")


def _last_common(runs: list[RunRecord]) -> int | None:
    common = set.intersection(*(set(r.evals) for r in runs)) if runs else set()
    return max(common) if common else None


def _spread(values: list[float]) -> str:
    """Mean ± SEM: one decimal for returns and large eigenvalues, three below 10 (a small model's
    eigenvalues, value errors) so that differences stay visible."""
    m, s = float(np.mean(values)), sem(values)
    d = 1 if abs(m) >= 10 else 3
    return f"{m:.{d}f} ± {s:.{d}f}" if math.isfinite(s) else f"{m:.{d}f} (one seed)"


def _figure(alt: str, draw: Callable[[], Path]) -> str:
    """A Markdown image line for the figure ``draw`` writes, or why there is none."""
    try:
        return f"\n![{alt}]({draw().name})"
    except ImportError:
        return "\n(no figure: matplotlib is not installed; pip install 'flatwm[report]')"


def _target(r: RunRecord) -> str:
    return str(r.sam.get("target", DEFAULT_TARGETS.get(r.agent, "dynamics")))


# ---- return against the radius -------------------------------------------------------------


def radius_rows(records: list[RunRecord]) -> list[dict[str, Any]]:
    """Per task with runs at two or more positive radii of one SAM target: the return per radius
    (and of the baseline, rho 0) at the last evaluation step all those runs reached."""
    rows: list[dict[str, Any]] = []
    by_task: dict[str, list[RunRecord]] = defaultdict(list)
    for r in records:
        by_task[r.task].append(r)
    for task, runs in sorted(by_task.items()):
        for target in sorted({_target(r) for r in runs if r.sam.get("rho")}):
            chosen = [r for r in runs if not r.sam.get("rho") or _target(r) == target]
            radii = sorted({float(r.sam["rho"]) for r in chosen if r.sam.get("rho")})
            step = _last_common(chosen)
            if len(radii) < 2 or step is None:
                continue
            for rho in [0.0, *radii]:
                group = [r for r in chosen if float(r.sam.get("rho") or 0.0) == rho]
                if group:
                    values = [r.evals[step] for r in group]
                    rows.append({"task": task, "target": target, "rho": rho, "step": step, "returns": values})
    return rows


def radius_section(records: list[RunRecord], out: Path | None) -> str:
    rows = radius_rows(records)
    if not rows:
        return ""
    paper = {(p["task"], float(p["rho"])): (p["mean"], p["sem"]) for p in _paper("paper_table5_6_rho_sweep.csv")}
    lines = [
        "## Return against SAM's radius",
        "",
        "| task | SAM on | rho | step | seeds | return (mean ± SEM) | the paper's |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ref = paper.get((_short(r["task"]), r["rho"]))
        lines.append(
            f"| {r['task']} | {r['target']} | {r['rho']:g} | {r['step']} | {len(r['returns'])} | {_spread(r['returns'])} | "
            f"{f'{ref[0]} ± {ref[1]}' if ref else '—'} |"
        )
    if out is not None:
        from flatwm.report import plots

        lines.append(
            _figure("return against the radius", lambda: plots.return_vs_radius(rows, out / "return_vs_radius.png"))
        )
    return "\n".join(lines) + "\n"


# ---- where SAM is applied ---------------------------------------------------------------------


def attachment_section(records: list[RunRecord]) -> str:
    """Per task with runs of two or more SAM targets: the return per target beside Table 7."""
    by_task: dict[str, list[RunRecord]] = defaultdict(list)
    for r in records:
        by_task[r.task].append(r)
    paper = {(p["task"], p["sam_applied_to"]): (p["mean"], p["sem"]) for p in _paper("paper_table7_attachment.csv")}
    lines: list[str] = []
    for task, runs in sorted(by_task.items()):
        targets = sorted({_target(r) for r in runs if r.sam.get("rho")})
        step = _last_common(runs)
        if len(targets) < 2 or step is None:
            continue
        if not lines:
            lines = [
                "## Where SAM is applied",
                "",
                "| task | SAM applied to | step | seeds | return (mean ± SEM) | the paper's |",
                "|---|---|---|---|---|---|",
            ]
        for target in ["none", *targets]:
            group = [
                r
                for r in runs
                if (not r.sam.get("rho")) == (target == "none") and (target == "none" or _target(r) == target)
            ]
            if not group:
                continue
            ref = paper.get((_short(task), target))
            values = [r.evals[step] for r in group]
            lines.append(
                f"| {task} | {target} | {step} | {len(values)} | {_spread(values)} | {f'{ref[0]} ± {ref[1]}' if ref else '—'} |"
            )
    return "\n".join(lines) + "\n" if lines else ""


# ---- the top Hessian eigenvalue ---------------------------------------------------------------


def _diagnostics(path: Path) -> dict[str, Any]:
    d = json.loads(path.read_text())
    return {"lambda_max_mean": float(d["lambda_max_mean"]), "r1": float(d["r1"]["mean"]), "step": d["step"]}


def hessian_section(records: list[RunRecord]) -> str:
    """lambda_max of the dynamics loss per task and method, from each run's ``diagnostics.json``."""
    found: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    missing, unreadable = 0, []
    for r in records:
        path = r.run_dir / "diagnostics.json"
        if not path.exists():
            missing += 1
            continue
        try:
            found[(r.task, r.method)].append(parse_file(path, _diagnostics))
        except RunError as err:
            unreadable.append(str(err))
    torn = [f"\n{len(unreadable)} run(s) have an unreadable diagnostics.json and are left out:"] if unreadable else []
    torn += [f"- {u}" for u in unreadable]
    lines = ["## Top Hessian eigenvalue of the dynamics loss", ""]
    if not found:
        lines.append(f"No run has diagnostics yet ({missing} without): run `flatwm diagnose` on the runs first.")
        return "\n".join(lines + torn) + "\n"
    paper = {p["task"]: p for p in _paper("paper_table8_hessian.csv")}
    lines += [
        "| task | method | runs | lambda_max (mean ± SEM) | R1 | step | the paper's |",
        "|---|---|---|---|---|---|---|",
    ]
    for (task, method), diags in sorted(found.items()):
        lam = [d["lambda_max_mean"] for d in diags]
        r1 = [d["r1"] for d in diags]
        ref = paper.get(_short(task), {}).get(f"{method}_lambda_max")
        lines.append(
            f"| {task} | {method} | {len(diags)} | {_spread(lam)} | {np.mean(r1):.3g} | "
            f"{', '.join(sorted({str(d['step']) for d in diags}))} | {ref or '—'} |"
        )
    if missing:
        lines.append(f"\n{missing} run(s) have no diagnostics.json and are left out.")
    return "\n".join(lines + torn) + "\n"


# ---- value error ------------------------------------------------------------------------------


def value_error_section(records: list[RunRecord], out: Path | None) -> str:
    """Mean |V - V-hat| per task and method at the last common evaluation step, and the figures."""
    with_values = [r for r in records if r.value_errors]
    if not with_values:
        return ""
    lines = [
        "## Value error",
        "",
        "| task | method | step | runs | mean abs(V - V-hat) (mean ± SEM over runs) |",
        "|---|---|---|---|---|",
    ]
    groups: dict[tuple[str, str], list[RunRecord]] = defaultdict(list)
    for r in with_values:
        groups[(r.task, r.method)].append(r)
    for (task, method), runs in sorted(groups.items()):
        steps = set.intersection(*({int(v["step"]) for v in r.value_errors} for r in runs))
        if not steps:
            continue
        at = max(steps)
        per_run = [float(np.mean([v["abs_error"] for v in r.value_errors if int(v["step"]) == at])) for r in runs]
        lines.append(f"| {task} | {method} | {at} | {len(runs)} | {_spread(per_run)} |")
    if out is not None:
        from flatwm.report import plots

        lines.append(_figure("value error", lambda: plots.value_error_figure(with_values, out / "value_error.png")))
    return "\n".join(lines) + "\n"


# ---- compute overhead -------------------------------------------------------------------------


def overhead_section(records: list[RunRecord], treated: str, control: str) -> str:
    """Wall time per environment step (updates included), ``treated`` over ``control``, per task."""
    speed: dict[tuple[str, str], list[float]] = defaultdict(list)
    for r in records:
        if r.finished and r.steps_per_second:  # a run still going has not paid its share of updates
            speed[(r.task, r.method)].append(r.steps_per_second)
    tasks = sorted({t for t, m in speed if (t, treated) in speed and (t, control) in speed})
    if not tasks:
        return ""
    lines = [
        "## Compute overhead",
        "",
        "Wall-clock seconds per environment step over whole finished runs (acting, updates, evaluation), from `train.csv`; runs on shared machines are noisy, `make bench` times updates side by side.",
        "",
        f"| task | {control} s/step | {treated} s/step | ratio |",
        "|---|---|---|---|",
    ]
    for task in tasks:
        a, b = 1.0 / np.mean(speed[(task, treated)]), 1.0 / np.mean(speed[(task, control)])
        lines.append(f"| {task} | {b:.4f} | {a:.4f} | {a / b:.2f}x |")
    return "\n".join(lines) + "\n"
