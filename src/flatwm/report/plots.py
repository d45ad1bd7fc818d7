"""Figures for a report (matplotlib, from ``pip install 'flatwm[report]'``)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from flatwm.report.load import RunRecord
from flatwm.report.stats import sem


def learning_curves(records: list[RunRecord], path: Path) -> Path:
    """Mean evaluation return per task and method over the steps all its seeds reached, with SEM bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r.task for r in records})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        groups: dict[str, list[RunRecord]] = defaultdict(list)
        for r in records:
            if r.task == task:
                groups[r.method].append(r)
        for method, runs in sorted(groups.items()):
            steps = sorted(set.intersection(*(set(r.evals) for r in runs)))
            if not steps:
                continue
            values = np.array([[r.evals[s] for s in steps] for r in runs])
            mean = values.mean(0)
            band = np.array([sem(values[:, i]) for i in range(len(steps))]) if len(runs) > 1 else np.zeros(len(steps))
            ax.plot(steps, mean, label=f"{method} ({len(runs)} seeds)")
            ax.fill_between(steps, mean - band, mean + band, alpha=0.25)
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
