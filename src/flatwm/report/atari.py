"""The Atari-100k part of a report (the paper's Table 1): raw and human-normalised scores per
game, the mean / median / IQM of the human-normalised scores with stratified-bootstrap 95% CIs,
and the probability that the treated method improves on the control, beside the paper's numbers."""

from __future__ import annotations

import csv
from importlib import resources

import numpy as np

from flatwm.envs.atari_scores import human_normalised, scores
from flatwm.report.stats import AGGREGATES, probability_of_improvement, stratified_bootstrap_ci
from flatwm.report.tables import Cell


def paper_table1() -> dict[str, dict[str, float]]:
    """Game -> the paper's Table 1 row (raw scores of each agent, rounded as published)."""
    with resources.files("flatwm.report").joinpath("data", "paper_table1_atari100k.csv").open(newline="") as f:
        return {row["game"]: {k: float(v) for k, v in row.items() if k != "game"} for row in csv.DictReader(f)}


def hns_matrix(cells: list[Cell], method: str, games: list[str], runs: int) -> np.ndarray:
    """(runs, games) human-normalised scores of ``method``: its first ``runs`` seeds per game."""
    by = {(c.task.partition("/")[2], c.method): c for c in cells}
    out = np.empty((runs, len(games)))
    for j, game in enumerate(games):
        c = by[(game, method)]
        order = np.argsort(c.seeds)[:runs]
        out[:, j] = [human_normalised(game, c.returns[i]) for i in order]
    return out


def atari_section(cells: list[Cell], treated: str, control: str, seed: int = 0, reps: int = 2000) -> str:
    """Markdown for the Atari cells among ``cells`` (empty when there are none)."""
    atari = [c for c in cells if c.task.startswith("atari/") and c.task.partition("/")[2] in scores()]
    if not atari:
        return ""
    paper = paper_table1()
    methods = sorted({c.method for c in atari})
    by = {(c.task.partition("/")[2], c.method): c for c in atari}
    games = sorted({c.task.partition("/")[2] for c in atari})
    lines = [
        "## Atari-100k",
        "",
        "| game | method | step | seeds | score (mean ± SEM) | human-normalised | the paper's TWISTER / +SAM |",
        "|---|---|---|---|---|---|---|",
    ]
    for game in games:
        ref = paper.get(game)
        shown_ref = f"{ref['twister']:.0f} / {ref['twister_sam']:.0f}" if ref else "—"
        for method in methods:
            c = by.get((game, method))
            if c is None:
                continue
            spread = f"{c.mean:.1f} ± {c.sem:.1f}" if np.isfinite(c.sem) else f"{c.mean:.1f} (one seed)"
            lines.append(
                f"| {game} | {method} | {c.step} | {len(c.seeds)} | {spread} | {human_normalised(game, c.mean):.3f} | {shown_ref} |"
            )
    both = [g for g in games if (g, treated) in by and (g, control) in by]
    lines.append("")
    if not both:
        lines.append(f"No game has runs of both {treated} and {control}: no aggregate comparison.")
        return "\n".join(lines) + "\n"
    runs = min(len(by[(g, m)].seeds) for g in both for m in (treated, control))
    rng = np.random.default_rng(seed)
    lines += [
        f"Human-normalised aggregates over {len(both)} game(s), {runs} run(s) per game and method "
        f"(stratified bootstrap, {reps} resamples, 95% CIs):",
        "",
        "| method | mean | median | IQM |",
        "|---|---|---|---|",
    ]
    matrices = {m: hns_matrix(atari, m, both, runs) for m in (control, treated)}
    for method, m in matrices.items():
        parts = []
        for name in ("mean", "median", "iqm"):
            point, lo, hi = stratified_bootstrap_ci(m, AGGREGATES[name], rng, reps=reps)
            parts.append(f"{point:.3f} [{lo:.3f}, {hi:.3f}]")
        lines.append(f"| {method} | " + " | ".join(parts) + " |")
    poi = probability_of_improvement(matrices[treated], matrices[control])
    lines.append(f"\nP({treated} > {control}) = {poi:.3f} (probability of improvement, averaged over games).")
    if runs < 2:
        lines.append("\nOne run per game and method: the CIs reflect no seed variation.")
    ref_games = [g for g in both if g in paper]
    if ref_games:
        ours = {
            m: float(np.mean([human_normalised(g, by[(g, m)].mean) for g in ref_games])) for m in (control, treated)
        }
        theirs = {
            k: float(np.mean([human_normalised(g, paper[g][k]) for g in ref_games])) for k in ("twister", "twister_sam")
        }
        lines.append(
            f"\nMean human-normalised score over the {len(ref_games)} game(s) the paper reports too: "
            f"{control} {ours[control]:.3f}, {treated} {ours[treated]:.3f}; "
            f"the paper's TWISTER {theirs['twister']:.3f}, TWISTER+SAM {theirs['twister_sam']:.3f} (from its rounded Table 1)."
        )
    return "\n".join(lines) + "\n"
