"""The offline study's report: what each SAM radius did to the world model, against radius 0.

Runs (directories holding ``final.json``, from ``flatwm offline`` or a ``command: offline``
sweep) are grouped by task, dataset, SAM target and number of updates (runs of different budgets
are never pooled); within a group by radius, seeds paired with radius 0's.
Every quantity is the run's last measurement (after its last update). For each radius and
quantity the table gives the mean over seeds ± SEM, and against radius 0 the relative change
under two definitions (``DEFINITIONS``) with a paired t-test (one-tailed, H1: the radius lowers
it, and two-tailed); the two-tailed p of every test in the report are adjusted together by Holm
and by Benjamini-Hochberg, and the report counts how many survive each. Figures:
held-out open-loop latent error against k per radius; lambda_max, held-out loss and the gap
against the radius; the held-out consistency loss over updates. Whether that loss has
flattened is tabled per radius: its change over the last quarter of the updates, the update
where it was lowest and how far above that lowest value it ended.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flatwm.report import files, offline_figures, offline_fit
from flatwm.report.offline_figures import Group
from flatwm.report.stats import adjust_family, paired_t_test, sem, two_tailed
from flatwm.train.logging import read_rows
from flatwm.train.offline import FINAL, LOG

# (column of the last measurement, what the table calls it); lower is better for each
QUANTITIES = (
    ("heldout_consistency", "held-out consistency (H)"),
    ("heldout_latent_1", "held-out latent err k=1"),
    ("heldout_latent_{K}", "held-out latent err k={K}"),
    ("heldout_reward_{K}", "held-out reward err k={K}"),
    ("heldout_value_mae", "held-out value err, mean abs(Q - G)"),
    ("heldout_value_centred_mae", "held-out value err, bias removed"),
    ("gap_consistency", "gap consistency"),
    ("gap_latent_{K}", "gap latent k={K}"),
    ("train_lambda_max", "lambda_max train"),
    ("heldout_lambda_max", "lambda_max held-out"),
)


ALPHA = 0.05

# one term-mode SAM update over a plain TD-MPC2 update at the offline study's shapes (walker-run, size 1,
# batch 64, one thread): medians 0.156 s / 0.117 s (benchmarks/results/tdmpc2_offline_shapes.json, AMD EPYC;
# 1.27 at batch 256, the FLOP ratio 1.22 at both)
SAM_COST = 1.34

DEFINITIONS = (
    "**Definitions.** Runs: every directory with a `final.json` under the paths above, grouped by task, dataset, "
    "SAM target and number of updates (budgets are never pooled); a radius's runs are paired with radius 0's by "
    "seed (a seed radius 0 lacks counts in mean ± SEM, not in the test). Each quantity is the run's last "
    "measurement, after its last update; lower is better for each. Mean ± SEM over seeds (SEM with ddof 1). "
    "With x_i a radius's value on seed i and x0_i radius 0's, the relative change has two definitions: "
    "`vs0_rel` = mean_i(x_i - x0_i) / |mean_i x0_i|, the mean paired difference over the radius-0 mean (a cell's "
    "first percentage), and `vs0_rel_per_seed` = mean_i((x_i - x0_i) / |x0_i|), the mean of the seeds' own "
    "relative changes (marked /seed). p: a paired t-test on x_i - x0_i with n - 1 degrees of freedom; one-tailed "
    "(`vs0_p_lower`) against H1: the radius lowers the quantity, two-tailed (`vs0_p_two`, in brackets) against "
    "H1: it changes it. The two-tailed p of every test in this report (all groups, radii and quantities) are "
    "adjusted as one family, by Holm (`vs0_p_two_holm`: family-wise error, any dependence) and by "
    "Benjamini-Hochberg (`vs0_p_two_bh`: false discovery rate, independent or positively dependent tests); "
    "one-tailed p are not adjusted. A test survives at 5% where its adjusted p < 0.05."
)


@dataclass
class OfflineRun:
    path: Path
    task: str
    dataset: str
    behaviour: str
    rho: float
    target: str
    seed: int
    open_loop: int
    last: dict[str, float]
    rows: list[dict[str, float]]
    update_seconds: float
    updates: int

    @property
    def group(self) -> Group:
        return self.task, self.dataset, self.target, self.updates


def _floats(row: dict[str, str]) -> dict[str, float]:
    out = {}
    for k, v in row.items():
        try:
            out[k] = float(v)
        except (TypeError, ValueError):
            continue
    return out


def find_offline_runs(paths: list[Path], skip: Callable[[Path, str], None]) -> list[OfflineRun]:
    """Every run directory with a ``final.json`` at or below ``paths``; an unreadable one is
    passed to ``skip`` with the reason and left out."""
    dirs = sorted(
        {p.parent for path in paths for p in ([path / FINAL] if (path / FINAL).exists() else path.rglob(FINAL))}
    )
    runs = []
    for d in dirs:
        try:
            final = json.loads((d / FINAL).read_text())
            cfg = json.loads((d / "config.json").read_text())
            rows = [_floats(r) for r in read_rows(d / LOG)]
            runs.append(
                OfflineRun(
                    d,
                    final["task"],
                    Path(final["dataset"]).stem,
                    final["behaviour"],
                    float(final["sam"]["rho"]),
                    str(final["sam"]["target"]),
                    int(final["seed"]),
                    int(cfg["open_loop"]),
                    _floats(final["last"]),
                    rows,
                    float(final["update_seconds"]),
                    int(final["updates"]),
                )
            )
        except (OSError, ValueError, KeyError, TypeError) as err:
            skip(d, f"{type(err).__name__}: {err}")
    return runs


def _key(column: str, K: int) -> str:
    return column.replace("{K}", str(K))


def _paired(runs: list[OfflineRun], base: list[OfflineRun], column: str) -> dict[str, Any] | None:
    by_seed = {r.seed: r.last.get(column, math.nan) for r in base}
    pairs = [(r.last.get(column, math.nan), by_seed[r.seed]) for r in runs if r.seed in by_seed]
    pairs = [(a, b) for a, b in pairs if math.isfinite(a) and math.isfinite(b)]
    if len(pairs) < 2:
        return None
    treated, control = [a for a, _ in pairs], [b for _, b in pairs]
    t, p_lower = paired_t_test(control, treated)  # H1: control > treated, i.e. the radius lowers it
    # t is nan when every pair is equal (no difference: p = 1 both ways), infinite when every pair differs alike
    p_two = two_tailed(t, p_lower)
    diff = float(np.mean(np.subtract(treated, control)))
    rel = diff / abs(float(np.mean(control))) if np.mean(control) else math.nan
    # |x0_i| so that a negative baseline (a gap can be) keeps the sign meaning the direction of change
    rel_per_seed = float(np.mean([(a - b) / abs(b) for a, b in pairs])) if all(control) else math.nan
    return dict(n=len(pairs), diff=diff, rel=rel, rel_per_seed=rel_per_seed, t=-t, p_lower=p_lower, p_two=p_two)


def adjust(rows: list[dict[str, Any]]) -> None:
    """Add Holm's and Benjamini-Hochberg's adjustments of the two-tailed p to every row with a test, as one
    family: the report prints them all, so a reader picking among them has picked among every one."""
    adjust_family(rows, "vs0_p_two")


def multiplicity_line(rows: list[dict[str, Any]]) -> str:
    tested = [r for r in rows if "vs0_p_two" in r]
    raw, bh, hm = (sum(r[k] < ALPHA for r in tested) for k in ("vs0_p_two", "vs0_p_two_bh", "vs0_p_two_holm"))
    return (
        f"**Tests.** {len(tested)} two-tailed tests (one per group, radius > 0 and quantity): {raw} with raw "
        f"p < {ALPHA:g}, {bh} survive Benjamini-Hochberg at {ALPHA:.0%}, {hm} survive Holm at {ALPHA:.0%}."
    )


def power_note(rows: list[dict[str, Any]]) -> str:
    """n paired seeds have 2^n sign patterns, so a test that only flips signs can't give p below 2^-n."""
    few = sorted({r["vs0_n"] for r in rows if "vs0_n" in r and r["vs0_n"] <= 5})
    if not few:
        return ""
    floors = ", ".join(f"{n} seeds: {2.0**-n:.3g} / {2.0 ** (1 - n):.3g}" for n in few)
    return (
        "**Power.** With n paired seeds no distribution-free test (sign, signed-rank, permutation) can give p "
        f"below 2^-n one-tailed / 2^(1-n) two-tailed ({floors}): every p here below that floor rests on the "
        "t-test's assumption that the paired differences are normal."
    )


def summary_rows(runs: list[OfflineRun]) -> list[dict[str, Any]]:
    """One row per (task, dataset, target, updates, radius, quantity): mean, SEM, seeds, and the paired
    test, its two-tailed p adjusted over all the rows' tests."""
    groups: dict[Group, dict[float, list[OfflineRun]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        groups[r.group][r.rho].append(r)
    out = []
    for (task, dataset, target, updates), by_rho in sorted(groups.items()):
        base = by_rho.get(0.0, [])
        K = min(r.open_loop for rs in by_rho.values() for r in rs)
        base_time = float(np.mean([r.update_seconds / r.updates for r in base])) if base else math.nan
        for rho, rs in sorted(by_rho.items()):
            per_update = float(np.mean([r.update_seconds / r.updates for r in rs]))
            for column, label in QUANTITIES:
                col = _key(column, K)
                values = [r.last.get(col, math.nan) for r in rs]
                values = [v for v in values if math.isfinite(v)]
                if not values:
                    continue
                test = _paired(rs, base, col) if rho > 0 else None
                out.append(
                    {
                        "task": task,
                        "dataset": dataset,
                        "target": target,
                        "updates": updates,
                        "rho": rho,
                        "quantity": col,
                        "label": _key(label, K),
                        "mean": float(np.mean(values)),
                        "sem": sem(values) if len(values) > 1 else math.nan,
                        "seeds": len(values),
                        "seconds_per_update": per_update,
                        "time_ratio": per_update / base_time if base_time else math.nan,
                        **({f"vs0_{k}": v for k, v in test.items()} if test else {}),
                    }
                )
    adjust(out)
    return out


def _fmt(x: float, digits: int = 3) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}g}"


def _pct(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{100 * x:+.1f}%"


def markdown(rows: list[dict[str, Any]], runs: list[OfflineRun]) -> str:
    lines = []
    keys = sorted({(r["task"], r["dataset"], r["target"], r["updates"]) for r in rows})
    for key in keys:
        task, dataset, target, _ = key
        mine = [r for r in rows if (r["task"], r["dataset"], r["target"], r["updates"]) == key]
        some = next(x for x in runs if x.group == key)
        lines += [
            f"### {task}, dataset `{dataset}`, SAM on {target}",
            "",
            f"Data: {some.behaviour}. Each cell: mean ± SEM over seeds after {some.updates} updates; "
            "below it, against radius 0 paired by seed: the relative change (of the means, and the mean "
            "per seed), p of a one-tailed paired t-test that the radius lowers it, and in brackets the "
            "two-tailed p, raw and adjusted by Holm and by Benjamini-Hochberg (see Definitions).",
            "",
        ]
        radii = sorted({r["rho"] for r in mine})
        labels = list(dict.fromkeys(r["label"] for r in mine))
        lines.append("| quantity | " + " | ".join(f"rho={rho:g}" for rho in radii) + " |")
        lines.append("|---|" + "---|" * len(radii))
        for label in labels:
            cells = []
            for rho in radii:
                r = next((x for x in mine if x["label"] == label and x["rho"] == rho), None)
                if r is None:
                    cells.append("-")
                    continue
                cell = f"{_fmt(r['mean'])} ± {_fmt(r['sem'], 2)} (n={r['seeds']})"
                if "vs0_p_lower" in r:
                    cell += (
                        f"<br>{_pct(r['vs0_rel'])} ({_pct(r['vs0_rel_per_seed'])}/seed)"
                        f"<br>p={_fmt(r['vs0_p_lower'], 2)} [{_fmt(r['vs0_p_two'], 2)}; "
                        f"Holm {_fmt(r['vs0_p_two_holm'], 2)}; BH {_fmt(r['vs0_p_two_bh'], 2)}]"
                    )
                cells.append(cell)
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        times = {r["rho"]: r for r in mine}
        lines.append(
            "| update time (s), ratio to rho=0 | "
            + " | ".join(f"{times[rho]['seconds_per_update']:.3f} ({_fmt(times[rho]['time_ratio'])}x)" for rho in radii)
            + " |"
        )
        lines.append("")
    return "\n".join(lines)


def convergence(run: OfflineRun, column: str = "heldout_consistency") -> dict[str, float]:
    """How one run's logged ``column`` ends: its relative change over the last quarter of the
    updates (from the last logged update at or before 3/4 of them), the update where it was lowest
    and how far above that lowest value it ended (relative)."""
    updates, values = offline_fit.curve(run, column)
    curve = list(zip(updates.tolist(), values.tolist()))
    if len(curve) < 2:
        return {}
    end_u, end = curve[-1]
    start_u, start = max((c for c in curve if c[0] <= 0.75 * end_u), default=curve[0])
    low_u, low = min(curve, key=lambda c: c[1])
    return {
        "from_update": start_u,
        "tail_change": end / start - 1 if start else math.nan,
        "lowest_update": low_u,
        "above_lowest": end / low - 1 if low else math.nan,
    }


def _pct_range(values: list[float]) -> str:
    if not values:
        return "-"
    mean = f"{100 * float(np.mean(values)):+.1f}%"
    return mean if len(values) == 1 else f"{mean} ({100 * min(values):+.1f} to {100 * max(values):+.1f})"


def convergence_markdown(runs: list[OfflineRun]) -> str:
    """Per (task, dataset, target, updates) and radius: whether the held-out and training consistency
    losses had flattened by the last update, over the seeds."""
    lines = [
        "### Has the loss flattened?",
        "",
        "Per radius, over seeds: the relative change of the consistency loss over the last quarter of the "
        "updates (mean, and the seeds' range), the update where the held-out loss was lowest (per seed), "
        "and how far above its lowest value it ended.",
        "",
    ]
    for group in sorted({r.group for r in runs}):
        mine = sorted((r for r in runs if r.group == group), key=lambda r: (r.rho, r.seed))
        lines += [
            f"{group[0]}, dataset `{group[1]}`, SAM on {group[2]}, after {group[3]} updates:",
            "",
            "| rho | held-out: change over last quarter | held-out: lowest at update | held-out: last above lowest "
            "| train: change over last quarter |",
            "|---|---|---|---|---|",
        ]
        for rho in sorted({r.rho for r in mine}):
            held = [convergence(r) for r in mine if r.rho == rho]
            train = [convergence(r, "train_consistency") for r in mine if r.rho == rho]
            held = [c for c in held if c]
            train = [c for c in train if c]
            starts = sorted({int(c["from_update"]) for c in held + train})
            lines.append(
                f"| {rho:g} | {_pct_range([c['tail_change'] for c in held])}"
                f"{' from ' + '/'.join(map(str, starts)) if starts else ''} "
                f"| {', '.join(str(int(c['lowest_update'])) for c in held) or '-'} "
                f"| {_pct_range([c['above_lowest'] for c in held])} "
                f"| {_pct_range([c['tail_change'] for c in train])} |"
            )
        lines.append("")
    return "\n".join(lines)


def report(paths: list[Path], out: Path, skip: Callable[[Path, str], None], sam_cost: float = SAM_COST) -> str:
    """Write ``report.md``, ``summary.csv``, ``comparisons.csv``, ``pooled.csv`` and the figures to ``out``;
    returns the markdown. ``sam_cost``: one SAM update's cost in plain updates (for equal compute)."""
    if not (math.isfinite(sam_cost) and sam_cost >= 1):
        raise ValueError(f"sam_cost must be a number >= 1 (a SAM update's cost in plain updates), got {sam_cost!r}")
    runs = find_offline_runs(paths, skip)
    if not runs:
        raise ValueError(f"no offline run (a directory with {FINAL}) at or below {', '.join(map(str, paths))}")
    out.mkdir(parents=True, exist_ok=True)
    rows = summary_rows(runs)
    files.write_csv(out / "summary.csv", rows)
    head = [f"{len(runs)} runs from {', '.join(map(str, paths))}.", DEFINITIONS, multiplicity_line(rows)]
    head += [note] if (note := power_note(rows)) else []
    text = "# flatwm offline study\n\n" + "".join(f"{h}\n\n" for h in head) + markdown(rows, runs)
    text += "\n" + convergence_markdown(runs)
    K = min(r.open_loop for r in runs)
    labels = {_key(c, K): _key(label, K) for c, label in QUANTITIES}
    fit_text, fit_rows = offline_fit.markdown(
        runs, [offline_fit.HELD, f"heldout_latent_{K}"], list(labels), labels, sam_cost
    )
    text += "\n" + fit_text
    for name, table in fit_rows.items():
        files.write_csv(out / f"{name}.csv", table)
    try:
        for p in offline_figures.figures(runs, out):
            text += f"\n![{p.stem}]({p.name})\n"
    except ImportError:
        text += "\n(no figures: matplotlib is not installed; pip install 'flatwm[report]')\n"
    files.write_text(out / "report.md", text)
    return text
