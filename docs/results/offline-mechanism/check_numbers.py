"""Every table and quoted figure of this study's README, recomputed from the raw runs.

Independent of flatwm's report code: it reads each run's ``final.json`` and ``offline.csv`` with the
standard library and tests with scipy. The definitions are the README's: a relative change is the
mean paired difference over the radius-0 mean (pairs by seed); p is the paired t-test, one-tailed
against H1: the radius lowers the quantity, two-tailed in brackets.

    python docs/results/offline-mechanism/check_numbers.py           # check: exit 1 naming each mismatch
    python docs/results/offline-mechanism/check_numbers.py --write   # rewrite the README's generated tables

The tables sit between ``<!-- numbers: TASK DATASET UPDATES -->`` and ``<!-- /numbers -->``; each
quoted figure in ``CLAIMS`` must appear in the README exactly as recomputed here.
"""

from __future__ import annotations

import argparse
import functools
import json
import re
import sys
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy import stats

HERE = Path(__file__).parent
README = HERE / "README.md"
# (updates, batch size) -> the runs; the batch-256 cell's task is keyed "walker-run@256"
RUNS = {
    (1500, 64): HERE / "runs" / "offline",
    (3000, 64): HERE / "runs" / "offline-walker-3000",
    (3000, 256): HERE / "runs" / "offline-batch-256",
}
COLUMNS = (
    ("heldout_lambda_max", "lambda_max, held-out split"),
    ("heldout_consistency", "held-out consistency loss"),
    ("heldout_latent_16", "held-out latent error, k=16"),
    ("gap_consistency", "gap (held-out - train), consistency"),
    ("heldout_value_mae", "value error"),
)
RADII = ((2.5e-5, "2.5e-5 (paper, DMC)"), (2.5e-4, "2.5e-4"), (1.25e-3, "1.25e-3 (paper, HumanoidBench)"),
         (1e-2, "1e-2"), (1e-1, "1e-1"))  # fmt: skip
BLOCK = re.compile(r"<!-- numbers: (\S+) (\S+) (\d+) -->\n(.*?)<!-- /numbers -->\n", re.S)

# (task, dataset, updates) -> rho -> seed -> {"last": {...}, "rows": [...]}
Runs = dict[tuple[str, str, int], dict[float, dict[int, dict]]]


def load() -> Runs:
    runs: Runs = defaultdict(lambda: defaultdict(dict))
    for (updates, batch), root in RUNS.items():
        for final_path in sorted(root.rglob("final.json")):
            final = json.loads(final_path.read_text())
            assert int(final["updates"]) == updates, final_path
            assert json.loads((final_path.parent / "config.json").read_text())["batch_size"] == batch, final_path
            lines = (final_path.parent / "offline.csv").read_text().splitlines()
            header = lines[0].split(",")
            rows = [dict(zip(header, line.split(","))) for line in lines[1:]]
            task = final["task"].split("/")[1] + ("" if batch == 64 else f"@{batch}")
            key = (task, Path(final["dataset"]).stem, updates)
            runs[key][float(final["sam"]["rho"])][int(final["seed"])] = {"last": final["last"], "rows": rows}
    return runs


RUNS_CACHE: Runs = {}


def paired(task: str, dataset: str, updates: int, rho: float, column: str) -> tuple[np.ndarray, np.ndarray]:
    cell = RUNS_CACHE[(task, dataset, updates)]
    seeds = sorted(set(cell[rho]) & set(cell[0.0]))
    x = np.array([float(cell[rho][s]["last"][column]) for s in seeds])
    x0 = np.array([float(cell[0.0][s]["last"][column]) for s in seeds])
    return x, x0


def rel(task: str, dataset: str, updates: int, rho: float, column: str) -> float:
    x, x0 = paired(task, dataset, updates, rho, column)
    return float((x - x0).mean() / abs(x0.mean()))


def p_one(task: str, dataset: str, updates: int, rho: float, column: str) -> float:
    x, x0 = paired(task, dataset, updates, rho, column)
    return float(stats.ttest_rel(x, x0, alternative="less").pvalue)


def p_two(task: str, dataset: str, updates: int, rho: float, column: str) -> float:
    x, x0 = paired(task, dataset, updates, rho, column)
    return float(stats.ttest_rel(x, x0).pvalue)


def pct(x: float) -> str:
    """A relative change as printed: one decimal, two significant digits below 0.1%."""
    v = 100 * x
    return f"{v:+.1f}%" if abs(v) >= 0.1 or v == 0 else f"{v:+.2g}%"


def pg(p: float) -> str:
    return f"{p:.2g}"


def table(task: str, dataset: str, updates: int) -> str:
    lines = [
        "| radius | " + " | ".join(label for _, label in COLUMNS) + " |",
        "|---|" + "---|" * len(COLUMNS),
    ]
    for rho, label in RADII:
        cells = []
        for column, _ in COLUMNS:
            args = (task, dataset, updates, rho, column)
            cells.append(f"{pct(rel(*args))} (p={pg(p_one(*args))} [{pg(p_two(*args))}])")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def lowest_update(task: str, dataset: str, updates: int, rho: float, seed: int) -> int:
    rows = RUNS_CACHE[(task, dataset, updates)][rho][seed]["rows"]
    return int(min(rows, key=lambda r: float(r["heldout_consistency"]))["update"])


def every_seed(task: str, dataset: str, updates: int) -> str:
    """Where radius 0's held-out loss was lowest, as '3000 (every seed)' when the seeds agree."""
    at = {lowest_update(task, dataset, updates, 0.0, s) for s in (1, 2, 3)}
    return f"{at.pop()} (every seed)" if len(at) == 1 else "/".join(map(str, sorted(at)))


def rng(values: list[float], fmt: Callable[[float], str]) -> str:
    return f"{fmt(min(values))} to {fmt(max(values))}"


def magnitude_range(values: list[float]) -> str:
    """'4.1-5.6%' from relative changes of one sign."""
    a = sorted(abs(100 * v) for v in values)
    return f"{a[0]:.1f}-{a[-1]:.1f}%"


W, D, H, W256 = "walker-run", "dog-run", "humanoid-run", "walker-run@256"
LAM, HC, LAT, GAP, VAL = (c for c, _ in COLUMNS)
CELLS_1500 = [(t, d, 1500) for t in (W, D, H) for d in ("random", "planner")]

# each returns a figure as the README quotes it; the check needs it verbatim in the README
CLAIMS: list[Callable[[], str]] = [
    # dog-run, random data, 1e-1
    lambda: (
        f"{pct(rel(D, 'random', 1500, 0.1, HC))} held-out consistency loss (one-tailed p = "
        f"{p_one(D, 'random', 1500, 0.1, HC):.1g})"
    ),
    lambda: (
        f"{pct(rel(D, 'random', 1500, 0.1, 'heldout_latent_1'))} one-step latent error (p = "
        f"{p_one(D, 'random', 1500, 0.1, 'heldout_latent_1'):.1g})"
    ),
    lambda: f"{pct(rel(D, 'random', 1500, 0.1, LAT))} at 16 steps (p = {p_one(D, 'random', 1500, 0.1, LAT):.2g})",
    # humanoid-run random, the consistency loss at every radius
    lambda: "consistency loss\n  " + ", ".join(pct(rel(H, "random", 1500, r, HC)) for r, _ in RADII),
    lambda: f"one-tailed p <= {max(p_one(H, 'random', 1500, r, LAM) for r, _ in RADII):.2g} at every radius)",
    # humanoid planned: the rise from 1.25e-3
    lambda: (
        f"1.25e-3 on ({pct(rel(H, 'planner', 1500, 1.25e-3, HC))}, two-tailed p = "
        f"{p_two(H, 'planner', 1500, 1.25e-3, HC):.2g}; {pct(rel(H, 'planner', 1500, 1e-2, HC))}, p = "
        f"{p_two(H, 'planner', 1500, 1e-2, HC):.2g}; {pct(rel(H, 'planner', 1500, 0.1, HC))}, p = "
        f"{p_two(H, 'planner', 1500, 0.1, HC):.1g})"
    ),
    # both kinds of data: lambda_max at 1.25e-3 on random and planned data, and at 1e-1
    lambda: (
        "1.25e-3, by "
        + magnitude_range([rel(t, "random", 1500, 1.25e-3, LAM) for t in (W, D, H)])
        + " on random data (one-tailed p <=\n  "
        + f"{max(p_one(t, 'random', 1500, 1.25e-3, LAM) for t in (W, D, H)):.2g}) and by "
        + magnitude_range([rel(t, "planner", 1500, 1.25e-3, LAM) for t in (W, D, H)])
        + f" on planned data (p <= {max(p_one(t, 'planner', 1500, 1.25e-3, LAM) for t in (W, D, H)):.2g})"
    ),
    lambda: (
        "at 1e-1 by "
        + f"{min(abs(100 * rel(*c, 0.1, LAM)) for c in CELLS_1500):.0f}-"
        + f"{max(abs(100 * rel(*c, 0.1, LAM)) for c in CELLS_1500):.0f}% (p <= "
        + f"{max(p_one(*c, 0.1, LAM) for c in CELLS_1500):.2g})"
    ),
    # dog-run at 1e-1 on both data
    lambda: (
        f"radius, 1e-1, lowered it: by {abs(100 * rel(D, 'random', 1500, 0.1, HC)):.0f}% on random data and "
        f"{abs(100 * rel(D, 'planner', 1500, 0.1, HC)):.0f}% on planned data"
    ),
    # walker-run at 3,000: random data
    lambda: f"Held-out lambda_max: {pct(rel(W, 'random', 3000, 1.25e-3, LAM))} at 1.25e-3",
    lambda: f"+{100 * rel(W, 'random', 3000, 1e-2, HC):.1f}% at 1e-2 ({p_two(W, 'random', 3000, 1e-2, HC):.2g}",
    lambda: (
        f"The 16-step latent error: {pct(rel(W, 'random', 3000, 1.25e-3, LAT))} "
        f"({p_two(W, 'random', 3000, 1.25e-3, LAT):.2g}), {pct(rel(W, 'random', 3000, 1e-2, LAT))} "
        f"({p_two(W, 'random', 3000, 1e-2, LAT):.2g}), +{100 * rel(W, 'random', 3000, 0.1, LAT):.0f}% "
        f"({p_two(W, 'random', 3000, 0.1, LAT):.1g})"
    ),
    # walker-run at 3,000: planned data
    lambda: f"Held-out lambda_max {pct(rel(W, 'planner', 3000, 2.5e-4, LAM))} at 2.5e-4",
    lambda: (
        f"{pct(rel(W, 'planner', 3000, 1e-2, HC))} at 1e-2 ({p_two(W, 'planner', 3000, 1e-2, HC):.2g}; "
        f"{pct(rel(W, 'planner', 1500, 1e-2, HC))})"
    ),
    # the comparisons beyond equal updates (their own family), from the reports' comparisons.csv
    lambda: comparison_counts(1500),
    lambda: comparison_counts(3000),
    lambda: f"planned -35% (BH {comparison(D, 'planner', 1500, 0.1, 'fit', 'p_two_bh'):.2g})",
    lambda: (
        f"(p = {comparison(D, 'planner', 1500, 0.1, 'early', 'p_two'):.2g}, BH "
        f"{comparison(D, 'planner', 1500, 0.1, 'early', 'p_two_bh'):.2g})"
    ),
    # the batch-256 cell against its batch-64 twin (walker-run random, 3,000 updates)
    *(
        (
            lambda col=col, label=label: (
                f"| {label}, 1.25e-3 / 1e-2 | {pct(rel(W, 'random', 3000, 1.25e-3, col))} / "
                f"{pct(rel(W, 'random', 3000, 1e-2, col))} | {pct(rel(W256, 'random', 3000, 1.25e-3, col))} (p = "
                f"{pg(p_two(W256, 'random', 3000, 1.25e-3, col))}) / {pct(rel(W256, 'random', 3000, 1e-2, col))} (p = "
                f"{pg(p_two(W256, 'random', 3000, 1e-2, col))}) |"
            )
        )
        for col, label in (
            (LAM, "held-out lambda_max"),
            (HC, "held-out consistency at equal updates"),
            ("heldout_value_centred_mae", "value error, bias removed"),
        )
    ),
    lambda: (
        f"| radius 0: held-out loss lowest at update | {every_seed(W, 'random', 3000)} | "
        + ", ".join(str(lowest_update(W256, "random", 3000, 0.0, s)) for s in (1, 2, 3))
        + " (ends"
    ),
    # the radius-0 curves: where dog-run random's held-out loss was lowest
    lambda: (
        "held-out consistency loss is lowest at update "
        + "/".join(sorted({str(lowest_update(D, "random", 1500, 0.0, s)) for s in (1, 2, 3)}))
    ),
]


# the comparisons beyond equal updates are read from the reports' comparisons.csv (flatwm report
# --offline computes them; tests/unit/test_report_offline_fit.py checks how), and only tabled here
COMPARED = re.compile(r"<!-- numbers: comparisons -->\n(.*?)<!-- /numbers -->\n", re.S)
REPORTS = {1500: HERE / "report" / "comparisons.csv", 3000: HERE / "report-walker-3000" / "comparisons.csv"}
COMPARED_ROWS = [
    (t, d, u, rho)
    for t, d, u, rho in [(t, d, 1500, 0.1) for t in (D, H, W) for d in ("random", "planner")]
    + [(W, d, 3000, rho) for rho in (0.1, 0.01) for d in ("random", "planner")]
]
NAMES = {"random": "random", "planner": "planned"}


@functools.cache
def comparison_rows() -> list[dict[str, str]]:
    import csv

    return [
        {**r, "updates": str(u)} for u, path in REPORTS.items() for r in csv.DictReader(path.open()) if r.get("p_two")
    ]


def comparisons_table() -> str:
    lines = [
        "| cell | rho | equal updates | equal fit | equal compute | r0 stopped early | both early |",
        "|---|---|---|---|---|---|---|",
    ]
    for task, dataset, updates, rho in COMPARED_ROWS:
        cells = []
        for comparison in ("updates", "fit", "compute", "early", "both_early"):
            r = comparison_row(task, dataset, updates, rho, comparison)
            mark = ("\\*" if float(r["p_two_bh"]) < 0.05 else "") + ("H" if float(r["p_two_holm"]) < 0.05 else "")
            cells.append(f"{pct(float(r['rel']))} ({float(r['p_two']):.2g}{mark})")
        name = f"{task.split('-')[0]} {NAMES[dataset]} {updates:,}"
        lines.append(f"| {name} | {rho:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def comparison_counts(updates: int) -> str:
    rows = [r for r in comparison_rows() if r["updates"] == str(updates)]
    raw, bh, holm = (sum(float(r[k]) < 0.05 for r in rows) for k in ("p_two", "p_two_bh", "p_two_holm"))
    return f"{len(rows)} at {updates:,} updates: {raw} raw p < 0.05, {bh} BH, {holm} Holm"


def comparison_row(task: str, dataset: str, updates: int, rho: float, comp: str) -> dict[str, str]:
    """The held-out consistency loss's row of one comparison, from the reports' comparisons.csv."""
    return next(
        x
        for x in comparison_rows()
        if x["task"] == f"dmc/{task}" and x["dataset"] == dataset and x["updates"] == str(updates)
        and float(x["rho"]) == rho and x["comparison"] == comp and x["quantity"] == HC
    )  # fmt: skip


def comparison(task: str, dataset: str, updates: int, rho: float, comp: str, key: str) -> float:
    return float(comparison_row(task, dataset, updates, rho, comp)[key])


def generated(text: str) -> str:
    text = BLOCK.sub(
        lambda m: f"<!-- numbers: {m[1]} {m[2]} {m[3]} -->\n{table(m[1], m[2], int(m[3]))}<!-- /numbers -->\n", text
    )
    return COMPARED.sub(lambda m: f"<!-- numbers: comparisons -->\n{comparisons_table()}<!-- /numbers -->\n", text)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--write", action="store_true", help="rewrite the README's generated tables")
    args = parser.parse_args()
    RUNS_CACHE.update(load())
    text = README.read_text()
    blocks = BLOCK.findall(text)
    if not blocks:
        print(f"{README}: no '<!-- numbers: ... -->' table", file=sys.stderr)
        return 1
    new = generated(text)
    if args.write:
        README.write_text(new)
        text = new
    problems = [
        f"table {task} {dataset} {updates} differs from the runs:\n{body}--- recomputed:\n{table(task, dataset, int(updates))}"
        for task, dataset, updates, body in blocks
        if body != table(task, dataset, int(updates))
    ] if not args.write else []  # fmt: skip
    compared = COMPARED.findall(text)
    if compared and not args.write and compared[0] != comparisons_table():
        problems.append(
            f"the comparisons table differs from the reports:\n{compared[0]}--- from them:\n{comparisons_table()}"
        )
    flat = " ".join(text.split())
    for claim in CLAIMS:
        quote = claim()
        if " ".join(quote.split()) not in flat:
            problems.append(f"not in the README as recomputed: {' '.join(quote.split())!r}")
    for p in problems:
        print(p, file=sys.stderr)
    n_runs = sum(len(seeds) for cell in RUNS_CACHE.values() for seeds in cell.values())
    print(f"{len(blocks)} tables and {len(CLAIMS)} quoted figures from {n_runs} runs: {len(problems)} mismatches")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
