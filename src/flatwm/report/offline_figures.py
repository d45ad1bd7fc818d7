"""The offline study's figures (:mod:`flatwm.report.offline` makes the tables): held-out
open-loop error against k per radius; lambda_max, held-out loss and the gap against the radius;
the held-out consistency loss over updates. One panel per (task, dataset, target, updates)."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from flatwm.report import files
from flatwm.report.stats import sem

# (task, dataset, SAM target, updates): the runs one table or panel compares
Group = tuple[str, str, str, int]


def group_title(group: Group) -> str:
    return f"{group[0]} ({group[1]}, {group[3]} updates)"


def figures(runs: list[Any], out: Path) -> list[Path]:
    """The study's figures from its runs (``flatwm.report.offline.OfflineRun``), one panel per group."""
    from flatwm.report.plots import _pyplot

    plt = _pyplot()
    groups = sorted({r.group for r in runs})
    paths = []

    def panels(title: str):  # noqa: ANN202
        fig, axes = plt.subplots(1, len(groups), figsize=(max(6.5, 4.3 * len(groups)), 3.6), squeeze=False)
        fig.suptitle(title, fontsize=9)
        return fig, axes[0]

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        files.save_figure(fig, out / name)
        plt.close(fig)
        paths.append(out / name)

    def by_rho(group: Group) -> dict[float, list[Any]]:
        d: dict[float, list[Any]] = defaultdict(list)
        for r in runs:
            if r.group == group:
                d[r.rho].append(r)
        return dict(sorted(d.items()))

    colours = plt.get_cmap("viridis")
    fig, axes = panels("held-out open-loop latent error after training, mean ± SEM over seeds")
    for ax, g in zip(axes, groups):
        rhos = by_rho(g)
        for i, (rho, rs) in enumerate(rhos.items()):
            K = min(r.open_loop for r in rs)
            ks = np.arange(1, K + 1)
            y = np.array([[r.last[f"heldout_latent_{k}"] for k in ks] for r in rs])
            c = "black" if rho == 0 else colours(i / max(len(rhos) - 1, 1))
            ax.plot(ks, y.mean(0), color=c, label=f"rho={rho:g}")
            if len(rs) > 1:
                e = y.std(0, ddof=1) / math.sqrt(len(rs))
                ax.fill_between(ks, y.mean(0) - e, y.mean(0) + e, color=c, alpha=0.15)
        ax.set_title(group_title(g), fontsize=9)
        ax.set_xlabel("open-loop steps k")
        ax.set_ylabel("latent MSE vs encoded z_{t+k}")
        ax.legend(fontsize=7)
    save(fig, "error_vs_horizon.png")

    for name, title, cols in (
        (
            "lambda_max_vs_radius.png",
            "lambda_max of the consistency loss (dynamics weights)",
            ("train_lambda_max", "heldout_lambda_max"),
        ),
        (
            "heldout_loss_vs_radius.png",
            "held-out consistency loss (training horizon) and gap",
            ("heldout_consistency", "gap_consistency"),
        ),
    ):
        fig, axes = panels(title + ", mean ± SEM")
        for ax, g in zip(axes, groups):
            rhos = by_rho(g)
            positive = [rho for rho in rhos if rho > 0]
            zero_at = min(positive) / 10 if positive else 1e-6
            for col, style in zip(cols, ("o-", "s--")):
                x = [rho if rho > 0 else zero_at for rho in rhos]
                ys = [[r.last.get(col, math.nan) for r in rs] for rs in rhos.values()]
                ax.errorbar(
                    x,
                    [np.mean(v) for v in ys],
                    yerr=[sem(v) if len(v) > 1 else 0 for v in ys],
                    fmt=style,
                    capsize=3,
                    label=col,
                )
            ax.set_xscale("log")
            ax.set_title(group_title(g), fontsize=9)
            ax.set_xlabel("SAM radius rho (leftmost point: rho=0)")
            ax.legend(fontsize=7)
        save(fig, name)

    fig, axes = panels("held-out consistency loss over training, mean over seeds")
    for ax, g in zip(axes, groups):
        rhos = by_rho(g)
        for i, (rho, rs) in enumerate(rhos.items()):
            updates = sorted(set.intersection(*({row["update"] for row in r.rows} for r in rs)))
            y = [
                np.mean([next(row["heldout_consistency"] for row in r.rows if row["update"] == u) for r in rs])
                for u in updates
            ]
            c = "black" if rho == 0 else colours(i / max(len(rhos) - 1, 1))
            ax.plot(updates, y, color=c, label=f"rho={rho:g}")
        ax.set_yscale("log")
        ax.set_title(group_title(g), fontsize=9)
        ax.set_xlabel("update")
        ax.legend(fontsize=7)
    save(fig, "heldout_curves.png")
    return paths
