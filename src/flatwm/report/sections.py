"""The report's study sections, each from run directories alone and each silent when its runs are
not there: return against SAM's radius (the paper's Table 5/6, Figure 5), where SAM is applied
(Table 7), the top Hessian eigenvalue per variant from ``flatwm diagnose`` (Table 8), value error
(Figure 3) and compute overhead (Appendix G). What is missing is said, never filled in."""

from __future__ import annotations

import csv
import json
import math
import re
from collections import defaultdict
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from flatwm.report.load import DEFAULT_TARGETS, RunError, RunRecord, parse_file
from flatwm.report.stats import paired_t_test, sem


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


def _spread_small(values: list[float]) -> str:
    """Mean ± SEM in significant digits, for quantities far below 1 (open-loop errors, R1)."""
    spread = f" ± {sem(values):.2g}" if len(values) > 1 else " (one seed)"
    return f"{np.mean(values):.3g}{spread}"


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


# ---- paired tests by seed -------------------------------------------------------------------


def paired_rows(
    values: dict[tuple[str, str, float], dict[int, float]], treated: str, control: str, lower_is_better: bool
) -> list[dict[str, Any]]:
    """``values[(task, method, rho)][seed]``: per task and treated radius, the one-tailed paired
    t-test over the seeds both arms have (``treated`` better: higher, or lower with
    ``lower_is_better``), as the returns table tests returns."""
    rows = []
    for (task, method, rho), by_seed in sorted(values.items()):
        if method != treated:
            continue
        base = [v for (t, m, _), v in values.items() if t == task and m == control]
        if len(base) != 1:  # none, or several baselines: nothing to pair with
            continue
        seeds = sorted(set(by_seed) & set(base[0]))
        if len(seeds) < 2:
            continue
        a, b = [by_seed[s] for s in seeds], [base[0][s] for s in seeds]
        t, p = paired_t_test(b, a) if lower_is_better else paired_t_test(a, b)
        rows.append(
            {"task": task, "rho": rho, "difference": float(np.mean(a) - np.mean(b)), "t": t, "p": p, "seeds": seeds}
        )
    return rows


def _paired_table(rows: list[dict[str, Any]], treated: str, control: str, quantity: str, better: str) -> list[str]:
    if not rows:
        return []
    lines = [
        "",
        f"{quantity}, {treated} against {control}, paired by seed (one-tailed: {treated} {better}; p not "
        "adjusted for multiplicity, descriptive where a study names its family elsewhere):",
        "",
        f"| task | {treated} rho | mean difference ({treated} - {control}) | t | p | seeds |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        t = "undefined (every seed tied)" if math.isnan(r["t"]) else f"{r['t']:.2f}"
        lines.append(f"| {r['task']} | {r['rho']:g} | {r['difference']:.4g} | {t} | {r['p']:.3f} | {len(r['seeds'])} |")
    return lines


# ---- the top Hessian eigenvalue and Theorem 1's terms ----------------------------------------


DIAGNOSTICS = "diagnostics.json"
KEPT = re.compile(r"diagnostics_(\d+)\.json")  # a kept checkpoint's (not, e.g., a study's diagnostics_biased.json)


def read_diagnosis(path: Path) -> dict[str, Any]:
    """A ``flatwm diagnose`` result; raises :class:`RunError` naming the file it cannot read."""
    return parse_file(path, lambda p: json.loads(p.read_text()))


def kept_diagnostics(records: list[RunRecord]) -> list[str]:
    """The names of the diagnoses of kept checkpoints (``diagnostics_<step>.json``) any run has,
    in step order."""
    steps = {int(m[1]) for r in records for p in r.run_dir.glob("diagnostics_*.json") if (m := KEPT.fullmatch(p.name))}
    return [f"diagnostics_{step}.json" for step in sorted(steps)]


def hessian_section(
    records: list[RunRecord], treated: str = "tdmpc2_sam", control: str = "tdmpc2", name: str = DIAGNOSTICS
) -> str:
    """lambda_max of the dynamics loss per task, split and method, from each run's ``name``
    (``diagnostics.json``, the last checkpoint's, or a kept one's), with paired tests by seed;
    Theorem 1's computable terms beside |V - V-hat| on the same episodes."""
    found: dict[tuple[str, str, float], list[tuple[RunRecord, dict[str, Any]]]] = defaultdict(list)
    missing = old = 0
    unreadable: list[str] = []
    for r in records:
        path = r.run_dir / name
        if not path.exists():
            missing += 1
            continue
        try:
            d = read_diagnosis(path)
        except RunError as err:
            unreadable.append(str(err))
            continue
        if "splits" not in d:
            old += 1
            continue
        found[(r.task, r.method, float(r.sam.get("rho") or 0.0))].append((r, d))
    torn = [f"\n{len(unreadable)} run(s) have an unreadable diagnostics.json and are left out:"] if unreadable else []
    torn += [f"- {u}" for u in unreadable]
    kept = f" at the kept checkpoint ({name})" if name != DIAGNOSTICS else ""
    lines = [f"## Top Hessian eigenvalue of the dynamics loss{kept}", ""]
    if not found:
        lines.append(
            f"No run has comparable diagnostics: {old} run(s) have a diagnostics.json from before the named splits "
            "(measured on each run's own end-of-run replay), to be measured again with `flatwm diagnose` on their "
            f"checkpoints; {missing} have none."
            if old
            else f"No run has diagnostics yet ({missing} without): run `flatwm diagnose` on the runs first."
        )
        return "\n".join(lines + torn) + "\n"
    loss = next(iter(found.values()))[0][1]["loss"]
    lines += [
        f"The loss: {loss}. lambda_max is that of the split's whole loss (Hessian-vector products over all "
        "of its batches); beside it, each batch's own lambda_max (mean ± SD over batches, mean over runs).",
        "",
        "| task | split | method | rho | runs | lambda_max (mean ± SEM) | per-batch lambda_max | step | the paper's |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    paper = {p["task"]: p for p in _paper("paper_table8_hessian.csv")}
    splits = sorted({s for group in found.values() for _, d in group for s in d["splits"]})
    for split in splits:
        for (task, method, rho), group in sorted(found.items()):
            diags = [d["splits"][split] for _, d in group if split in d["splits"]]
            if not diags:
                continue
            spread = [d["per_batch_spread"] for d in diags]
            sd = [s["std"] for s in spread if s["std"] is not None]
            per_batch = f"{np.mean([s['mean'] for s in spread]):.3g}" + (f" ± {np.mean(sd):.3g}" if sd else "")
            ref = paper.get(_short(task), {}).get(f"{method}_lambda_max")
            steps = ", ".join(sorted({str(d["step"]) for _, d in group}))
            lines.append(
                f"| {task} | {split} | {method} | {rho:g} | {len(diags)} | {_spread([d['lambda_max'] for d in diags])} | "
                f"{per_batch} | {steps} | {ref or '—'} |"
            )
    lines += _paired_by_split(
        found,
        splits,
        lambda d, split: d["splits"][split]["lambda_max"] if split in d["splits"] else None,
        (treated, control),
        "lambda_max on the {split} split",
        "flatter",
    )
    lines += _loss_lines(found, splits)
    lines += _open_loop_lines(found, splits, treated, control)
    lines += _r1_lines(found, splits, treated, control)
    lines += _theorem_lines(found, treated, control)
    if missing:
        lines.append(f"\n{missing} run(s) have no {name} and are left out.")
    if old:
        lines.append(
            f"\n{old} run(s) have a diagnostics.json from before the named splits and are left out: "
            "run `flatwm diagnose` on their checkpoints again."
        )
    return "\n".join(lines + torn) + "\n"


def _loss_lines(
    found: dict[tuple[str, str, float], list[tuple[RunRecord, dict[str, Any]]]], splits: list[str]
) -> list[str]:
    """Each split's loss (the one whose curvature the table above measures) per arm, descriptive:
    how well each arm fits its replay and the held-out data, beside how flat its minimum is."""
    rows = [
        f"| {task} | {split} | {method} | {rho:g} | {len(values)} | {_spread_small(values)} |"
        for split in splits
        for (task, method, rho), group in sorted(found.items())
        if (values := [d["splits"][split]["loss"] for _, d in group if "loss" in d["splits"].get(split, {})])
    ]
    if not rows:
        return []
    return [
        "",
        "### The loss at the diagnosed weights",
        "",
        "Each split's loss, the one whose curvature is measured (descriptive: a flatter minimum that fits its "
        "replay less well, or the held-out data better, shows here).",
        "",
        "| task | split | method | rho | runs | loss (mean ± SEM) |",
        "|---|---|---|---|---|---|",
        *rows,
    ]


def _open_loop_lines(
    found: dict[tuple[str, str, float], list[tuple[RunRecord, dict[str, Any]]]],
    splits: list[str],
    treated: str,
    control: str,
) -> list[str]:
    """The open-loop latent error at its longest horizon per split and arm (``flatwm diagnose``
    measures it for TD-MPC2), with the paired tests."""

    horizons = {
        len(loop["latent"])
        for group in found.values()
        for _, d in group
        for split in splits
        if (loop := d["splits"].get(split, {}).get("open_loop", {})).get("latent")
    }
    if not horizons:
        return []
    horizon = max(horizons)  # runs diagnosed with another --open-loop are left out, not compared at another k

    def last(d: dict[str, Any], split: str) -> float | None:
        loop = d["splits"].get(split, {}).get("open_loop", {})
        return loop["latent"][-1] if len(loop.get("latent", [])) == horizon else None

    lines = [
        "",
        f"### Open-loop latent error at k = {horizon}",
        "",
        f"The dynamics rolled {horizon} steps from the encoded z_t under the logged actions against the encoded "
        f"z_(t+{horizon}) (MSE over latent dims), on fixed windows of the split spread evenly over every start.",
        "",
        f"| task | split | method | rho | runs | latent error, k={horizon} (mean ± SEM) |",
        "|---|---|---|---|---|---|",
    ]
    for split in splits:
        for (task, method, rho), group in sorted(found.items()):
            values = [v for _, d in group if (v := last(d, split)) is not None]
            if values:
                lines.append(f"| {task} | {split} | {method} | {rho:g} | {len(values)} | {_spread_small(values)} |")
    lines += _paired_by_split(
        found,
        splits,
        last,
        (treated, control),
        f"the open-loop latent error at k = {horizon} on the {{split}} split",
        "lower",
    )
    return lines


def _r1_lines(
    found: dict[tuple[str, str, float], list[tuple[RunRecord, dict[str, Any]]]],
    splits: list[str],
    treated: str,
    control: str,
) -> list[str]:
    """R1 of each split's loss at the radii every diagnosis measured (``flatwm diagnose --rho``;
    radius 0 is ``||grad||^2``), per split and arm, with the paired tests at each radius."""
    measured = [
        set(d["splits"][s]["r1"])
        for g in found.values()
        for _, d in g
        for s in splits
        if "r1" in d["splits"].get(s, {})
    ]
    radii = sorted(set.intersection(*measured), key=float) if measured else []
    if not radii:
        return []
    dropped = sorted(set.union(*measured) - set(radii), key=float)
    without = sum(1 for g in found.values() for _, d in g if not any("r1" in x for x in d["splits"].values()))
    notes = [f"{without} diagnosis(es) without R1 (from before it was measured) are left out of this table."] * bool(
        without
    ) + [f"Radii some diagnoses lack, left out: {', '.join(dropped)}."] * bool(dropped)
    lines = [
        "",
        "### First-order sharpness R1 of the split's loss",
        "",
        "R1 at radius r: the largest ||grad L(w + e)||^2 that 20 steps of projected ascent find on the ball "
        "||e|| <= r (a lower bound of the maximum; at r = 0 the squared gradient norm), L the split's whole loss, "
        "at the radii every diagnosis measured (`flatwm diagnose --rho`), the same for every arm."
        + "".join(f" {n}" for n in notes),
        "",
        "| task | split | method | rho | runs | " + " | ".join(f"R1 at r={r} (mean ± SEM)" for r in radii) + " |",
        "|---|---|---|---|---|" + "---|" * len(radii),
    ]
    for split in splits:
        for (task, method, rho), group in sorted(found.items()):
            r1s = [d["splits"][split]["r1"] for _, d in group if "r1" in d["splits"].get(split, {})]
            if not r1s:
                continue
            cells = [_spread_small([x[r] for x in r1s]) for r in radii]
            lines.append(f"| {task} | {split} | {method} | {rho:g} | {len(r1s)} | " + " | ".join(cells) + " |")
    for r in radii:
        lines += _paired_by_split(
            found,
            splits,
            lambda d, split, r=r: d["splits"].get(split, {}).get("r1", {}).get(r),
            (treated, control),
            f"R1 at r = {r} on the {{split}} split",
            "flatter",
        )
    return lines


def _paired_by_split(
    found: dict[tuple[str, str, float], list[tuple[RunRecord, dict[str, Any]]]],
    splits: list[str],
    value: Callable[[dict[str, Any], str], float | None],
    arms: tuple[str, str],
    quantity: str,
    better: str,
) -> list[str]:
    """Per split, ``value(diagnosis, split)`` (None: not measured there) of the treated arm against
    the control, paired by seed (one-tailed: lower is ``better``); ``quantity`` names it, with
    ``{split}`` for the split."""
    treated, control = arms
    lines = []
    for split in splits:
        values = {
            key: {r.seed: v for r, d in group if (v := value(d, split)) is not None} for key, group in found.items()
        }
        rows = paired_rows(values, treated, control, lower_is_better=True)
        lines += _paired_table(rows, treated, control, quantity.format(split=split), better)
    return lines


def _theorem_lines(
    found: dict[tuple[str, str, float], list[tuple[RunRecord, dict[str, Any]]]], treated: str, control: str
) -> list[str]:
    with_terms = {key: [(r, d["theorem1"]) for r, d in group if "theorem1" in d] for key, group in found.items()}
    with_terms = {key: group for key, group in with_terms.items() if group}
    if not with_terms:
        return []
    first = next(iter(with_terms.values()))[0][1]
    lines = [
        "",
        f"### Theorem 1: {first['name']}",
        "",
        f"On {first['episodes']} fresh greedy episode(s) per run of the final policy, the environment seeded with "
        f"{first['seed']} for every run: L-hat the mean one-step latent error on their transitions, R1 of that "
        "loss at the run's training radius, M_loss the largest one-step error, n the transitions, and |V - V-hat| "
        "on the same episodes (mean over runs). Omega is not computable from a run: these terms are not a bound.",
        "",
        "| task | method | rho | runs | L-hat | R1 at rho | M_loss | n | sqrt(M_loss / n) | abs(V - V-hat) (mean ± SEM) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (task, method, rho), group in sorted(with_terms.items()):
        terms = [t for _, t in group]
        lines.append(
            f"| {task} | {method} | {rho:g} | {len(terms)} | {np.mean([t['l_hat'] for t in terms]):.3g} | "
            f"{np.mean([t['r1_at_training_radius'] for t in terms]):.3g} | {np.mean([t['m_loss'] for t in terms]):.3g} | "
            f"{int(np.mean([t['n'] for t in terms]))} | {np.mean([t['sqrt_m_loss_over_n'] for t in terms]):.3g} | "
            f"{_spread([t['value_error']['mean_abs_error'] for t in terms])} |"
        )
    values = {key: {r.seed: t["value_error"]["mean_abs_error"] for r, t in group} for key, group in with_terms.items()}
    lines += _paired_table(
        paired_rows(values, treated, control, lower_is_better=True),
        treated,
        control,
        "abs(V - V-hat) on the diagnosed episodes",
        "closer",
    )
    return lines


# ---- value error ------------------------------------------------------------------------------


# (value_error.csv column, its name in a test's caption, what it is); the second only where the agent
# values every state it visits (TD-MPC2)
VALUE_MEASURES = (
    ("abs_error", "abs(V - V-hat)", "abs(V - V-hat) at each episode's first state"),
    (
        "centred_mae_states",
        "value error, bias removed",
        "mean abs(e - mean e) along each episode, e = V-hat(s_t) - G_t over the starts with a complete return "
        "(the error with the episode's bias removed)",
    ),
)


def value_error_section(
    records: list[RunRecord], out: Path | None, treated: str = "tdmpc2_sam", control: str = "tdmpc2"
) -> str:
    """Per value-error measure (``VALUE_MEASURES``): the mean over evaluation episodes per task and
    method at the last common evaluation step, paired tests by seed; and the figures."""
    with_values = [r for r in records if r.value_errors]
    if not with_values:
        return ""
    lines = ["## Value error", ""]
    groups: dict[tuple[str, str, float], list[RunRecord]] = defaultdict(list)
    for r in with_values:
        groups[(r.task, r.method, float(r.sam.get("rho") or 0.0))].append(r)  # radii never pooled
    for key, name, what in VALUE_MEASURES:
        if not any(key in v for r in with_values for v in r.value_errors):
            continue
        lines += [
            f"**{what}**",
            "",
            "| task | method | rho | step | runs | mean ± SEM over runs |",
            "|---|---|---|---|---|---|",
        ]
        paired: dict[tuple[str, str, float], dict[int, float]] = defaultdict(dict)
        for (task, method, rho), runs in sorted(groups.items()):
            steps = set.intersection(*({int(v["step"]) for v in r.value_errors if key in v} for r in runs))
            if not steps:
                continue
            at = max(steps)
            per_run = [float(np.mean([v[key] for v in r.value_errors if int(v["step"]) == at])) for r in runs]
            lines.append(f"| {task} | {method} | {rho:g} | {at} | {len(runs)} | {_spread(per_run)} |")
            for r, e in zip(runs, per_run):
                paired[(task, method, rho)][r.seed] = e
        lines += _paired_table(
            paired_rows(paired, treated, control, lower_is_better=True),
            treated,
            control,
            f"{name} at each method's last common evaluation step",
            "closer",
        )
        lines.append("")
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
