"""Figures for a report (matplotlib, from ``pip install 'flatwm[report]'``)."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from flatwm.report import files
from flatwm.report.load import RunRecord
from flatwm.report.stats import sem


def learning_curves(
    records: list[RunRecord],
    path: Path,
    group: Callable[[RunRecord], Any] = lambda r: r.method,
    label: Callable[[Any], str] = str,
    every_seed: bool = False,
) -> Path:
    """Per task, the mean evaluation return of each group of runs (a method; or ``group``, named by
    ``label``) over the steps all its seeds reached, with SEM bands; with ``every_seed``, each seed's
    own curve drawn thin in its group's colour beside the mean."""
    plt = _pyplot()

    tasks = sorted({r.task for r in records})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        groups: dict[Any, list[RunRecord]] = defaultdict(list)
        for r in records:
            if r.task == task:
                groups[group(r)].append(r)
        for i, (key, runs) in enumerate(sorted(groups.items())):
            colour = f"C{i}"
            if every_seed:
                for r in runs:
                    steps = sorted(r.evals)
                    ax.plot(steps, [r.evals[s] for s in steps], color=colour, alpha=0.3, linewidth=0.8)
            steps = sorted(set.intersection(*(set(r.evals) for r in runs)))
            if not steps:
                continue
            values = np.array([[r.evals[s] for s in steps] for r in runs])
            mean = values.mean(0)
            band = np.array([sem(values[:, j]) for j in range(len(steps))]) if len(runs) > 1 else np.zeros(len(steps))
            width = 2.0 if every_seed else None
            ax.plot(steps, mean, color=colour, linewidth=width, label=f"{label(key)} ({len(runs)} seeds)")
            ax.fill_between(steps, mean - band, mean + band, color=colour, alpha=0.25)
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return")
        ax.legend(fontsize=8)
    fig.tight_layout()
    files.save_figure(fig, path)
    plt.close(fig)
    return path


def _pyplot():  # noqa: ANN202 - matplotlib's module
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def return_vs_radius(rows: list[dict], path: Path) -> Path:
    """Mean return ± SEM against rho (log scale) per task and SAM target; the baseline as a line."""
    plt = _pyplot()
    keys = sorted({(r["task"], r["target"]) for r in rows})
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.2), squeeze=False)
    for ax, (task, target) in zip(axes[0], keys):
        mine = [r for r in rows if (r["task"], r["target"]) == (task, target)]
        sam = [r for r in mine if r["rho"] > 0]
        x = [r["rho"] for r in sam]
        y = [float(np.mean(r["returns"])) for r in sam]
        err = [0.0 if len(r["returns"]) < 2 else sem(r["returns"]) for r in sam]
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=f"SAM on {target}")
        for r in mine:
            if r["rho"] == 0:
                ax.axhline(float(np.mean(r["returns"])), color="gray", linestyle="--", label="no SAM")
        ax.set_xscale("log")
        ax.set_title(task)
        ax.set_xlabel("SAM radius rho")
        ax.set_ylabel(f"return at step {mine[0]['step']}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    files.save_figure(fig, path)
    plt.close(fig)
    return path


def value_error_figure(records: list[RunRecord], path: Path) -> Path:
    """Left: V-hat(s0) against the discounted return collected, at each run's last evaluation.
    Right: mean |V - V-hat| over training per task and method."""
    plt = _pyplot()
    fig, (scatter, curve) = plt.subplots(1, 2, figsize=(9, 3.4))
    groups: dict[tuple[str, str], list[RunRecord]] = defaultdict(list)
    for r in records:
        groups[(r.task, r.method)].append(r)
    for (task, method), runs in sorted(groups.items()):
        label = f"{task} {method}"
        last = [
            (v["v_mc"], v["v_hat"])
            for r in runs
            for v in r.value_errors
            if v["step"] == max(w["step"] for w in r.value_errors)
        ]
        if last:
            mc, hat = zip(*last)
            scatter.scatter(mc, hat, s=12, label=label)
        steps = sorted(set.intersection(*({v["step"] for v in r.value_errors} for r in runs)))
        if steps:
            err = [np.mean([v["abs_error"] for r in runs for v in r.value_errors if v["step"] == s]) for s in steps]
            curve.plot(steps, err, marker=".", label=label)
    lims = scatter.get_xlim()
    scatter.plot(lims, lims, color="gray", linewidth=0.8)
    scatter.set_xlabel("discounted return collected (V)")
    scatter.set_ylabel("value predicted at s0 (V-hat)")
    curve.set_xlabel("environment steps")
    curve.set_ylabel("mean |V - V-hat|")
    for ax in (scatter, curve):
        ax.legend(fontsize=7)
    fig.tight_layout()
    files.save_figure(fig, path)
    plt.close(fig)
    return path
