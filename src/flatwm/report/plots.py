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
            width = 2.0 if every_seed else None
            _mean_band(ax, steps, values, colour, f"{label(key)} ({len(runs)} seeds)", linewidth=width)
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return")
        ax.legend(fontsize=8)
    fig.tight_layout()
    files.save_figure(fig, path)
    plt.close(fig)
    return path


def _mean_band(ax: Any, steps: list, values: np.ndarray, colour: str, label: str, **line: Any) -> None:
    """The mean over rows of ``values`` (runs x steps) as a line, ± its SEM as a band (none for one run)."""
    mean = values.mean(0)
    band = np.array([sem(values[:, j]) for j in range(len(steps))]) if len(values) > 1 else np.zeros(len(steps))
    ax.plot(steps, mean, color=colour, label=label, **line)
    ax.fill_between(steps, mean - band, mean + band, color=colour, alpha=0.25)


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
    """Per task (a column): V-hat(s0) against the discounted return collected at each run's last
    evaluation, then each value-error measure over training, per arm (method and radius, never
    pooled) its mean over runs ± SEM at the evaluation steps all its runs reached."""
    plt = _pyplot()
    tasks = sorted({r.task for r in records})
    measures = [(k, n) for k, n in (("abs_error", "|V - V-hat| at s0"), ("centred_mae_states", "bias removed"))]
    measures = [(k, n) for k, n in measures if any(k in v for r in records for v in r.value_errors)]
    fig, axes = plt.subplots(
        1 + len(measures), len(tasks), figsize=(4.2 * len(tasks), 3.0 * (1 + len(measures))), squeeze=False
    )
    for col, task in enumerate(tasks):
        groups: dict[tuple[str, float], list[RunRecord]] = defaultdict(list)
        for r in records:
            if r.task == task:
                groups[(r.method, float(r.sam.get("rho") or 0.0))].append(r)
        scatter = axes[0][col]
        for i, ((method, rho), runs) in enumerate(sorted(groups.items())):
            label, colour = (method if rho == 0 else f"{method} rho={rho:g}"), f"C{i}"
            last = [(v["v_mc"], v["v_hat"]) for r in runs for v in r.value_errors if v["step"] == max(w["step"] for w in r.value_errors)]  # fmt: skip
            if last:
                mc, hat = zip(*last)
                scatter.scatter(mc, hat, s=12, color=colour, label=label)
            for ax, (key, name) in zip(axes[1:, col], measures):
                steps = sorted(set.intersection(*({v["step"] for v in r.value_errors if key in v} for r in runs)))
                if not steps:
                    continue
                per_run = np.array([[np.mean([v[key] for v in r.value_errors if v["step"] == s]) for s in steps] for r in runs])  # fmt: skip
                _mean_band(ax, steps, per_run, colour, f"{label} ({len(runs)} runs)", marker=".")
                ax.set_xlabel("environment steps")
                ax.set_ylabel(f"value error, {name}")
        (x0, x1), (y0, y1) = scatter.get_xlim(), scatter.get_ylim()
        scatter.plot([min(x0, y0), max(x1, y1)], [min(x0, y0), max(x1, y1)], color="gray", linewidth=0.8)
        scatter.set_title(task)
        scatter.set_xlabel("discounted return collected (V)")
        scatter.set_ylabel("value predicted at s0 (V-hat)")
        for ax in axes[:, col]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    files.save_figure(fig, path)
    plt.close(fig)
    return path
