"""The online study's paired tests, recomputed from the runs' files and checked against ``flatwm
report``'s section "Each SAM arm against radius 0": the returns from each run's ``eval.csv``, the
mechanism's measures from its ``value_error.csv`` and ``diagnostics*.json``.

Independent of flatwm's report code: the standard library reads the files, scipy tests. The
definitions are the report's: a task's evaluation steps are those every run of it reached; *final*
is the return at the last of them, *auc* the trapezoidal area over them divided by their span,
*final_equal_compute* the arm's return at step N / cost (interpolated) against radius 0's at N,
*auc_equal_compute* each run's mean return over the compute window [first x max(1, cost), N x
min(1, cost)] plain steps (computed here by the change of variables c = step x cost: the arm's
mean over steps [lo / cost, hi / cost], radius 0's over [lo, hi]). The mechanism: the value errors'
mean over the episodes of the last evaluation step every run of the task has them at, and per
diagnosis (@end: ``diagnostics.json``; @K: ``diagnostics_K.json``) and split lambda_max and R1 at
each radius > 0, and on the common split the consistency loss and the open-loop latent error at
the longest horizon. Pairs by seed; rel is the mean paired difference over radius 0's mean; p
one-tailed in the paper's direction (returns: the arm higher; the mechanism: the arm lower),
two-tailed beside it; Fisher's combination of the returns' one-tailed p over tasks per arm and
metric; Holm and Benjamini-Hochberg over every test, returns, mechanism and Fisher's together (the
report's family: a paired test by its two-tailed p, a combination by its own).

    python docs/results/online-cpu/check_returns.py RUNS... --sam-cost C                  # the tables
    python docs/results/online-cpu/check_returns.py RUNS... --sam-cost C --report REPORT.md   # and check them
    python docs/results/online-cpu/check_returns.py RUNS... --sam-cost C --seeds 2,3,4,5      # seed 1 left out

RUNS...: the folders (or run directories) the report was given.

``--seeds`` keeps only those seeds (the study's tests without seed 1, whose baseline runs chose the
tasks; check them against ``flatwm report`` given only those seeds' run directories).

``--sam-cost`` must be the one the report was made with (``flatwm report --sam-cost``). Exit 1,
naming each difference, where the report's tables disagree beyond their printed rounding.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy import stats

METRICS = ("final", "auc", "final_equal_compute", "auc_equal_compute")


# an arm: (agent, SAM target, rho); radius 0 is (agent, "", 0.0), as the report labels them
Arm = tuple[str, str, float]


def load(roots: list[Path], seeds: set[int] | None = None) -> dict[str, dict[Arm, dict[int, Path]]]:
    """task -> arm -> seed -> run directory, of ``seeds`` (all where None)."""
    runs: dict[str, dict[Arm, dict[int, Path]]] = defaultdict(lambda: defaultdict(dict))
    # a run is a directory with a config.json, as the report reads them, evaluated yet or not
    for path in sorted(
        {
            p
            for root in roots
            for p in ([root / "config.json"] if (root / "config.json").exists() else root.rglob("config.json"))
        }
    ):
        config = json.loads(path.read_text())
        sam = config.get("sam") or {}
        rho = float(sam.get("rho") or 0.0)
        arm = (config["agent"], str(sam.get("target", "")) if rho else "", rho)
        if seeds is None or int(config["seed"]) in seeds:
            if int(config["seed"]) in runs[config["task"]][arm]:
                sys.exit(f"{path.parent}: a second run of {arm} seed {config['seed']}")
            runs[config["task"]][arm][int(config["seed"])] = path.parent
    return runs


def returns(run: Path) -> dict[int, float]:
    if not (run / "eval.csv").exists():
        return {}
    with (run / "eval.csv").open() as f:
        return {int(r["step"]): float(r["episode_reward"]) for r in csv.DictReader(f)}


def value_errors(run: Path) -> list[dict[str, str]]:
    path = run / "value_error.csv"
    if not path.exists():
        return []
    with path.open() as f:
        return list(csv.DictReader(f))


def measures(run: Path, at_step: int | None) -> dict[str, tuple[float, object]]:
    """The mechanism's measures of one run, named as the report names them, each with the step it
    was measured at (a pair is compared only at one step)."""
    out = {}
    rows = [r for r in value_errors(run) if at_step is not None and int(r["step"]) == at_step]
    for column, name in (("centred_mae_states", "value error, bias removed"), ("abs_error", "abs(V - V-hat)")):
        values = [float(r[column]) for r in rows if r.get(column)]
        if values:
            out[f"{name} @{at_step}"] = sum(values) / len(values), at_step
    for path in run.glob("diagnostics*.json"):
        kept = re.fullmatch(r"diagnostics(?:_([1-9]\d*|0))?\.json", path.name)  # the report's names only
        if kept is None:
            continue
        at = kept[1] or "end"
        try:
            diagnosis = json.loads(path.read_text())
        except (OSError, ValueError):  # unreadable: the report leaves it out too
            continue
        step = diagnosis.get("step")
        for split, m in diagnosis.get("splits", {}).items():
            if "lambda_max" in m:
                out[f"{split} lambda_max @{at}"] = m["lambda_max"], step
            out |= {
                f"{split} R1 r={radius} @{at}": (v, step) for radius, v in m.get("r1", {}).items() if float(radius) > 0
            }
            if split == "train":  # fit, not generalisation: no claim says SAM lowers it
                continue
            if "loss" in m:
                out[f"{split} consistency loss @{at}"] = m["loss"], step
            latent = m.get("open_loop", {}).get("latent") or []
            if latent:
                out[f"{split} open-loop k={len(latent)} @{at}"] = latent[-1], step
    return out


def mean_over(curve: dict[int, float], steps: list[int], lo: float, hi: float) -> float:
    """The mean of the curve, linear between its returns at ``steps``, over steps [lo, hi]
    (NaN where that is not inside them)."""
    if not steps[0] <= lo < hi <= steps[-1]:
        return math.nan
    x = [lo] + [s for s in steps if lo < s < hi] + [hi]
    return float(np.trapezoid(np.interp(x, steps, [curve[s] for s in steps]), x) / (hi - lo))


def read_at(curve: dict[int, float], step: float) -> float:
    """The return at ``step``, linear between evaluations (NaN outside them)."""
    x = sorted(curve)
    return float(np.interp(step, x, [curve[s] for s in x])) if x[0] <= step <= x[-1] else math.nan


def holm(p: list[float]) -> list[float]:
    order = np.argsort(p)
    out, running = np.empty(len(p)), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(p) - rank) * p[i]))
        out[i] = running
    return out.tolist()


def bh(p: list[float]) -> list[float]:
    order = np.argsort(p)[::-1]
    out, running = np.empty(len(p)), 1.0
    for rank, i in zip(range(len(p), 0, -1), order):
        running = min(running, p[i] * len(p) / rank)
        out[i] = running
    return out.tolist()


def paired(values: list[tuple[float, float]], higher: bool) -> dict | None:
    """The test of the finite pairs; None for fewer than two."""
    values = [(a, b) for a, b in values if math.isfinite(a) and math.isfinite(b)]
    if len(values) < 2:
        return None
    x, x0 = np.array(values).T
    d = x - x0
    one = stats.ttest_rel(x, x0, alternative="greater" if higher else "less")
    return {
        "t": one.statistic,
        "seeds": len(values), "arm": x.mean(), "r0": x0.mean(), "difference": d.mean(),
        "rel": d.mean() / abs(x0.mean()) if x0.mean() else math.nan,
        # every pair tied: scipy's p is NaN, the report's 1 (no evidence either way)
        "p_one": np.nan_to_num(one.pvalue, nan=1.0),
        "p_two": np.nan_to_num(stats.ttest_rel(x, x0).pvalue, nan=1.0),
        # the smallest true difference a one-tailed 5% test detects with 80% power at this spread
        "mde": (stats.t.ppf(0.95, len(d) - 1) + stats.t.ppf(0.8, len(d) - 1)) * d.std(ddof=1) / math.sqrt(len(d)),
        "d": d,
    }  # fmt: skip


def label(arm: Arm) -> str:
    return f"{arm[0]}_sam[{arm[1]}] rho={arm[2]:g}"


def tests(roots: list[Path], cost: float, seeds: set[int] | None = None) -> tuple[list[dict], list[dict]]:
    """The paired tests and Fisher's combinations, each with its Holm and BH p over all of them."""
    rows = []
    for task, arms in sorted(load(roots, seeds).items()):
        curves = {arm: {seed: returns(run) for seed, run in by_seed.items()} for arm, by_seed in arms.items()}
        steps = sorted(set.intersection(*(set(e) for seeds in curves.values() for e in seeds.values())))
        valued = [{int(r["step"]) for r in value_errors(run)} for by_seed in arms.values() for run in by_seed.values()]
        at_step = max(set.intersection(*valued), default=None)
        for arm, by_seed in sorted(curves.items()):
            base = (arm[0], "", 0.0)
            if arm[2] == 0 or base not in arms:
                continue
            if steps:  # the returns; the mechanism below is tested whether or not the runs share a step
                first, last = steps[0], steps[-1]
                pairs = [(by_seed[s], curves[base][s]) for s in sorted(by_seed) if s in curves[base]]
                # the compute both spent, [first, last] x cost, on each one's own step axis; written out, not
                # as (first * cost) / cost, which rounds below ``first`` and leaves the window (cost 1.09)
                arm_window, base_window = (
                    ((first, last / cost), (first * cost, last))
                    if cost >= 1
                    else ((first / cost, last), (first, last * cost))
                )
                for metric in METRICS:
                    if metric == "final":
                        values = [(a[last], b[last]) for a, b in pairs]
                    elif metric == "auc":
                        values = [
                            (mean_over(a, steps, first, last), mean_over(b, steps, first, last)) for a, b in pairs
                        ]
                    elif metric == "final_equal_compute":
                        values = [(read_at(a, last / cost), b[last]) for a, b in pairs]
                    else:
                        values = [
                            (mean_over(a, steps, *arm_window), mean_over(b, steps, *base_window)) for a, b in pairs
                        ]
                    if test := paired(values, higher=True):
                        rows.append({"task": task, "label": label(arm), "name": metric, "metric": True} | test)
            both = [s for s in sorted(by_seed) if s in arms[base]]
            mine = [(measures(arms[arm][s], at_step), measures(arms[base][s], at_step)) for s in both]
            for name in sorted({k for a, b in mine for k in a if k in b}):
                values = [
                    (a[name][0], b[name][0]) for a, b in mine if name in a and name in b and a[name][1] == b[name][1]
                ]
                if test := paired(values, higher=False):
                    rows.append({"task": task, "label": label(arm), "name": name, "metric": False} | test)
    combined = defaultdict(list)
    for r in rows:
        if r["metric"] and not math.isnan(r["t"]):  # every pair tied: no t, left out as the report does
            combined[(r["label"], r["name"])].append(r["p_one"])
    fisher = []
    for (lab, metric), ps in sorted(combined.items()):
        if len(ps) < 2:  # one task: its own test again, as the report leaves it out
            continue
        x2 = -2 * sum(math.log(p) if p > 0 else -math.inf for p in ps)
        fisher.append({"label": lab, "name": metric, "tasks": len(ps), "chi2": x2, "p": stats.chi2.sf(x2, 2 * len(ps))})
    family = [r["p_two"] for r in rows] + [f["p"] for f in fisher]
    for key, adjust in (("holm", holm), ("bh", bh)):
        for r, q in zip(rows + fisher, adjust(family)):
            r[key] = q
    for r in rows:  # at Holm's first step: two-tailed 0.05 / m, one tail 0.025 / m
        n = len(r["d"])
        r["mde_holm"] = (
            (stats.t.ppf(1 - 0.025 / len(family), n - 1) + stats.t.ppf(0.8, n - 1)) * r["d"].std(ddof=1) / math.sqrt(n)
        )
    return rows, fisher


def fisher_table(fisher: list[dict]) -> str:
    lines = ["| arm | metric | tasks | X² | p | Holm | BH |", "|---|---|---|---|---|---|---|"]
    for f in fisher:
        lines.append(
            f"| {f['label']} | {f['name']} | {f['tasks']} | {f['chi2']:.2f} | {f['p']:.2g} | {f['holm']:.2g} | {f['bh']:.2g} |"
        )
    return "\n".join(lines) + "\n"


def table(rows: list[dict]) -> str:
    lines = [
        "| task | arm | test | seeds | arm | radius 0 | rel | p one-tailed | p two-tailed | Holm | BH | MDE |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['label']} | {r['name']} | {r['seeds']} | {r['arm']:.4g} | {r['r0']:.4g} | "
            f"{100 * r['rel']:+.1f}% | {r['p_one']:.2g} | {r['p_two']:.2g} | {r['holm']:.2g} | {r['bh']:.2g} | "
            f"{r['mde']:.4g} |"
        )
    return "\n".join(lines) + "\n"


CELLS = ("seeds", "arm", "radius 0", "difference", "rel", "p one", "p two", "Holm", "BH", "MDE")


def report_rows(text: str) -> dict[tuple[str, str, str], list[str]]:
    """The report's two tables (returns: ``| task | arm | metric | step | ...``; the mechanism:
    ``| task | arm | measure | ...``) as (task, arm label, metric or measure) -> the cells ``CELLS``."""
    found, columns = {}, None
    for line in text.splitlines():
        if line.startswith(("| task | arm | metric |", "| task | arm | measure |")):
            columns = line.split(" | ")[2]
            continue
        if columns is None or not line.startswith("| ") or line.startswith("|---"):
            columns = None if not line.startswith("|") else columns
            continue
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        task, arm, name, rest = cells[0], cells[1], cells[2], cells[4:] if columns == "metric" else cells[3:]
        seeds, value, value0, difference, p_one, p_two, mde = rest[:7]
        if p_two == "-":  # fewer than two pairs: no test
            continue
        diff, rel = re.fullmatch(r"(\S+) \((\S+)%\)", difference).groups()
        two, holm_, bh_ = re.fullmatch(r"(\S+) \[(\S+); (\S+)\]", p_two).groups()
        found[(task, arm, name)] = [seeds, value, value0, diff, rel, p_one, two, holm_, bh_, mde.split(" (")[0]]
    return found


def report_fisher(text: str) -> dict[tuple[str, str], list[str]]:
    """The report's Fisher table as (arm label, metric) -> [tasks, X², p, Holm, BH]."""
    found, inside = {}, False
    for line in text.splitlines():
        if line.startswith("| arm | metric | tasks | X² |"):
            inside = True
            continue
        if not inside or line.startswith("|---"):
            continue
        if not line.startswith("| "):
            inside = False
            continue
        arm, metric, tasks, x2, p = (c.strip() for c in line.strip().strip("|").split(" | "))
        two, holm_, bh_ = re.fullmatch(r"(\S+) \[(\S+); (\S+)\]", p).groups()
        found[(arm, metric)] = [tasks, x2, two, holm_, bh_]
    return found


def power_ranges(text: str) -> tuple[list[float], int, list[float]] | None:
    """The power paragraph's final-return MDE ranges (%, unadjusted and under Holm) and family size."""
    m = re.search(
        r"difference of (\d+)% to (\d+)% of radius 0's mean \(80% power, one-tailed 5%\), and under Holm over "
        r"the (\d+) tests \(its first step: p < 0.05 / \d+\) one of (\d+)% to (\d+)%",
        text,
    )
    if m is None:
        return None
    a, b, n, c, d = (int(g) for g in m.groups())
    return [a, b], n, [c, d]


def close(a: float, b: float, rel: float) -> bool:
    return math.isclose(a, b, rel_tol=rel)


def check(rows: list[dict], fisher: list[dict], report: Path) -> list[str]:
    """Each report row against the recomputation, to the report's printed digits."""
    text = report.read_text()
    found = report_rows(text)
    problems = []
    theirs_fisher = report_fisher(text)
    for f in fisher:
        key = (f["label"], f["name"])
        if key not in theirs_fisher:
            problems.append(f"Fisher {key}: not in {report}")
            continue
        tasks, x2, *ps = theirs_fisher.pop(key)
        if int(tasks) != f["tasks"] or not (
            math.isclose(float(x2), f["chi2"], abs_tol=0.006) or x2 == f"{f['chi2']:.2f}"
        ):
            problems.append(f"Fisher {key}: report {tasks} tasks, X² {x2}; recomputed {f['tasks']}, {f['chi2']:.2f}")
        for n, a, b in zip(("p", "Holm", "BH"), (f["p"], f["holm"], f["bh"]), ps):
            if f"{a:.2g}" != b and not close(a, float(b), 0.02):
                problems.append(f"Fisher {key} {n}: report {b}, recomputed {a:.2g}")
    problems += [f"Fisher {key}: in the report, not in the runs" for key in theirs_fisher]
    finals = [r for r in rows if r["name"] == "final" and r["r0"]]
    stated = power_ranges(text)
    if finals and stated is None:
        problems.append(f"{report}: no power statement of the final return's MDE")
    elif finals and stated is not None:
        plain, m, under = stated
        mine_plain = [100 * r["mde"] / abs(r["r0"]) for r in finals]
        mine_holm = [100 * r["mde_holm"] / abs(r["r0"]) for r in finals]
        if m != len(rows) + len(fisher):
            problems.append(f"power: report's family of {m} tests, recomputed {len(rows) + len(fisher)}")
        for what, theirs, mine in (("unadjusted", plain, mine_plain), ("under Holm", under, mine_holm)):
            if any(abs(t - v) > 0.51 for t, v in zip(theirs, (min(mine), max(mine)))):
                problems.append(
                    f"power {what}: report {theirs[0]}% to {theirs[1]}%, recomputed {min(mine):.1f}% to {max(mine):.1f}%"
                )
    for r in rows:
        key = (r["task"], r["label"], r["name"])
        if key not in found:
            problems.append(f"{key}: not in {report}")
            continue
        theirs = found.pop(key)
        value, diff = ("{:.1f}", "{:+.1f}") if r["metric"] else ("{:.4g}", "{:+.3g}")
        mine = (str(r["seeds"]), value.format(r["arm"]), value.format(r["r0"]), diff.format(r["difference"]),
                f"{100 * r['rel']:+.1f}", f"{r['p_one']:.2g}", f"{r['p_two']:.2g}", f"{r['holm']:.2g}",
                f"{r['bh']:.2g}", value.format(r["mde"]))  # fmt: skip
        for n, a, b in zip(CELLS, mine, theirs):
            # the last printed digit may round either way from numbers equal to float precision
            one_decimal = n == "rel" or (r["metric"] and n in ("arm", "radius 0", "difference", "MDE"))
            if a != b and not math.isclose(float(a), float(b), rel_tol=0.02 if n.startswith(("p", "H", "B")) else 2e-3, abs_tol=0.051 if one_decimal else 0):  # fmt: skip
                problems.append(f"{key} {n}: report {b}, recomputed {a}")
    problems += [f"{key}: in the report, not in the runs" for key in found]
    return problems


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path, nargs="+", help="the folders (or run directories) the report was given")
    parser.add_argument("--sam-cost", type=float, required=True, help="the report's --sam-cost")
    parser.add_argument("--report", type=Path, help="a report.md to check against the recomputation")
    parser.add_argument("--seeds", default="", help="comma-separated seeds to keep (default: every seed)")
    args = parser.parse_args()
    try:
        seeds = {int(s) for s in args.seeds.split(",")} if args.seeds else None
    except ValueError:
        parser.error(f"--seeds {args.seeds!r}: expected comma-separated integers, e.g. 2,3,4,5")
    if not args.sam_cost > 0:
        parser.error(f"--sam-cost {args.sam_cost}: expected a cost > 0 (one SAM step in plain ones)")
    rows, fisher = tests(args.runs, args.sam_cost, seeds)
    if not rows:
        print(
            f"{' '.join(map(str, args.runs))}: no paired test: no task has a SAM arm and radius 0 on two seeds or more",
            file=sys.stderr,
        )
        return 1
    print(table(rows), end="")
    print("\n" + fisher_table(fisher), end="")
    if args.report:
        problems = check(rows, fisher, args.report)
        for p in problems:
            print(p, file=sys.stderr)
        print(
            f"{len(rows)} tests and {len(fisher)} Fisher combinations checked against {args.report}: "
            f"{len(problems)} mismatches"
        )
        return 1 if problems else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
