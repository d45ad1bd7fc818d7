"""The commands over many runs: sweep, diagnose, report."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from flatwm.config import ConfigError, at_least, check_value


def cmd_sweep(args: argparse.Namespace) -> int:
    from flatwm.experiments import expand, load_spec
    from flatwm.experiments.local import STOP_GRACE, default_workers, progress_table, run_local, state_of, summary
    from flatwm.experiments.spec import check_tasks

    threads = (
        at_least(1)  # Ray reserves whole CPUs for a task
        if args.engine == "ray"
        else (lambda v: v >= -1, ">= 1, 0 (torch's default) or -1 (follow the free cores)")
    )
    check_value("--workers", args.workers, (lambda v: v >= 0, ">= 1, or 0 (cores / threads)"), integer=True)
    check_value("--threads", args.threads, threads, integer=True)
    check_value("--retries", args.retries, at_least(0), integer=True)
    check_value("--gpus", args.gpus, at_least(0))
    grace = STOP_GRACE if args.grace is None else args.grace
    check_value("--grace", grace, at_least(0))
    spec = load_spec(Path(args.spec))
    runs = expand(spec, Path(args.out))
    for note in check_tasks(runs):
        print(f"flatwm sweep: warning: {note}", file=sys.stderr)
    if args.dry_run:  # reads the run directories, writes nothing
        print(f"{len(runs)} runs of sweep {spec['name']!r} under {Path(args.out) / str(spec['name'])}:")
        for r in runs:
            state, why = state_of(r)
            if state == "new" and r.continues is not None:
                why = f"starts from the matching run under {r.continues}"
            print(f"  {r.id}  {state:10s}  {r.label()}{'  (' + why + ')' if why else ''}")
        return 0
    workers = args.workers or default_workers(args.threads)
    print(f"sweep {spec['name']!r}: {len(runs)} runs, {workers} workers x {args.threads} threads, engine {args.engine}")

    def report(outcome, done: int, total: int) -> None:  # noqa: ANN001
        tail = f" ({outcome.seconds:.0f} s)" if outcome.seconds else ""
        why = f": {outcome.error.strip().splitlines()[-1]}" if outcome.error else ""
        print(f"[{done}/{total}] {outcome.status:8s} {outcome.run.label()}{tail}{why}", flush=True)

    steps = {r.id: r.budget() for r in runs}

    def progress(finished: set[str]) -> None:
        print(progress_table(runs, finished, steps), flush=True)

    live = progress if args.progress_every > 0 else None
    if args.engine == "ray":
        from flatwm.experiments.ray import run_ray

        outcomes = run_ray(runs, args.threads, args.gpus, args.retries, args.address, report, live, args.progress_every)
    else:
        outcomes = run_local(runs, workers, args.threads, args.retries, report, live, args.progress_every, grace)
    line, code = summary(outcomes)
    print(line)
    return code


def cmd_diagnose(args: argparse.Namespace) -> int:
    from flatwm.diagnostics.run import SPLITS, check_settings, diagnose_run, find_runs, invalid_radii, output_name

    if Path(args.checkpoint).name != args.checkpoint or not args.checkpoint.endswith(".pt"):
        raise ConfigError(
            f"--checkpoint {args.checkpoint!r}: expected a file name in the run directory, like checkpoint_5000.pt"
        )
    bad = invalid_radii(args.rho)
    if bad:
        raise ConfigError(
            f"--rho {bad[0]!r}: expected a finite radius >= 0 (R1 is measured at radius 0 and at each --rho)"
        )
    splits = tuple(s for s in args.splits.split(",") if s)
    settings = {
        "splits": splits,
        "radii": tuple(args.rho),
        "k": args.k,
        "max_iter": args.max_iter,
        "common_episodes": args.common_episodes,
        "theorem_episodes": args.theorem_episodes,
        "spread_batches": args.spread_batches,
        "open_loop": args.open_loop,
        "open_loop_windows": args.open_loop_windows,
    }
    check_settings(**settings, label=lambda name: "--" + name.replace("_", "-"))  # --rho is checked above
    runs = find_runs(Path(args.path), args.checkpoint)
    common = None
    if "common" in splits:
        common = Path(args.path) / "common" if args.common == "auto" else Path(args.common)
    header = " ".join(f"{f'lambda_max[{s}]':>20s}" for s in splits)
    print(f"{'run':50s} {header} {'L-hat':>9s} {'R1(rho_train)':>13s} {'|V - V-hat|':>11s}")
    skipped = 0
    for run_dir in runs:
        try:
            r = diagnose_run(
                run_dir,
                common=common,
                common_seed=args.common_seed,
                slq=args.slq,
                seed=args.seed,
                checkpoint_name=args.checkpoint,
                **settings,
            )
        except (ValueError, KeyError, TypeError, OSError, ImportError, RuntimeError) as err:
            # one bad run stops no other
            print(f"flatwm diagnose: warning: skipped {run_dir}: {err}", file=sys.stderr)
            skipped += 1
            continue
        lams = " ".join(f"{r['splits'][s]['lambda_max']:20.4g}" for s in splits)
        th = r.get("theorem1")
        terms = (
            f"{th['l_hat']:9.3g} {th['r1_at_training_radius']:13.3g} {th['value_error']['mean_abs_error']:11.3f}"
            if th
            else f"{'-':>9s} {'-':>13s} {'-':>11s}"
        )
        print(f"{str(run_dir)[-50:]:50s} {lams} {terms}")
    done = len(runs) - skipped
    if not done:
        raise ConfigError(f"none of the {len(runs)} runs could be diagnosed (warnings above)")
    theorem = (
        f"; L-hat, R1 and |V - V-hat| on {args.theorem_episodes} fresh greedy episode(s): Theorem 1's computable "
        "part, Omega omitted, not a bound"
        if args.theorem_episodes > 0
        else ""
    )
    print(
        f"wrote {output_name(args.checkpoint)} in {done} run director{'y' if done == 1 else 'ies'} "
        f"(splits: {', '.join(splits)}, of {', '.join(SPLITS)}{theorem})"
        + (f"; skipped {skipped} (warnings above)" if skipped else "")
    )
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from flatwm.report import files
    from flatwm.report.atari import atari_section
    from flatwm.report.html import to_html
    from flatwm.report.load import load_runs
    from flatwm.report.online import section as online_section
    from flatwm.report.plots import learning_curves
    from flatwm.report.sections import (
        attachment_section,
        hessian_section,
        kept_diagnostics,
        overhead_section,
        radius_section,
        value_error_section,
    )
    from flatwm.report.tables import comparisons, markdown, paper_dmc_gains, returns_table

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file; give a directory for report.md and its figures")
    skipped: list[str] = []

    def skip(run_dir: Path, problem: str) -> None:  # one bad run stops no other
        print(f"flatwm report: warning: skipped {run_dir}: {problem}", file=sys.stderr)
        skipped.append(problem)

    if args.sam_cost is not None and not (math.isfinite(args.sam_cost) and args.sam_cost >= 1):
        raise ConfigError(f"--sam-cost {args.sam_cost!r}: expected a number >= 1 (a SAM step's cost in plain steps)")
    if args.offline:
        from flatwm.report.offline import SAM_COST, report

        sam_cost = SAM_COST if args.sam_cost is None else args.sam_cost  # checked above
        text = report([Path(p) for p in args.runs], out, skip, sam_cost)
        files.write_text(out / "index.html", to_html(text, "flatwm offline study"))
        print(text)
        print(f"wrote {out / 'report.md'}, its CSVs (summary, comparisons, pooled) and {out / 'index.html'}")
        return 0

    records = load_runs([Path(p) for p in args.runs], skip)
    if not records:
        raise ConfigError(f"none of the {len(skipped)} run directories could be read: {skipped[0]}")
    cells = returns_table(records, args.step)
    methods = sorted(
        {r.method for r in records} | {c.method for c in cells}
    )  # with a radius where a method has several
    for flag, given in (("--treated", args.treated), ("--control", args.control)):
        if given and given not in methods:
            raise ConfigError(f"{flag} {given!r} matches no run; the runs' methods are {methods}")
    agents = sorted({r.agent for r in records})
    default = agents[0] if len(agents) == 1 else "tdmpc2"
    treated = args.treated or f"{default}_sam"
    control = args.control or default
    comp = comparisons(cells, treated, control)
    out.mkdir(parents=True, exist_ok=True)
    unfinished = [r for r in records if not r.finished]
    text = f"# flatwm report\n\n{len(records)} runs from {', '.join(args.runs)}."
    if unfinished:
        text += (
            f" {len(unfinished)} of them have not reached their budget (still running, or stopped): "
            "tables compare at the last step every run of a task reached."
        )
    tasks = sorted({r.task for r in records})
    unshared = [t for t in tasks if not set.intersection(*(set(r.evals) for r in records if r.task == t))]
    if unshared:
        text += (
            f" No evaluation step is shared by every run of {', '.join(unshared)} (a run without an evaluation "
            "yet?), so the tables that compare returns leave it out: pass only the runs to compare."
        )
    if skipped:
        text += f"\n\n{len(skipped)} run directories could not be read and are left out:\n\n"
        text += "\n".join(f"- {problem}" for problem in skipped)
    text += "\n\n" + markdown(cells, comp, treated, control)
    text += "\n" + atari_section(cells, treated, control)
    for section in (
        online_section(records, out, paper_dmc_gains(), args.sam_cost),
        radius_section(records, out),
        attachment_section(records),
        value_error_section(records, out, treated, control),
        hessian_section(records, treated, control),
        *(hessian_section(records, treated, control, name) for name in kept_diagnostics(records)),
        overhead_section(records, treated, control),
    ):
        if section:
            text += "\n" + section
    try:
        figure = learning_curves(records, out / "learning_curves.png")
        text += f"\n![learning curves]({figure.name})\n"
    except ImportError:
        text += "\n(no figures: matplotlib is not installed; pip install 'flatwm[report]')\n"
    files.write_text(out / "report.md", text)
    files.write_text(out / "index.html", to_html(text))
    print(text)
    print(f"wrote {out / 'report.md'} and {out / 'index.html'}")
    return 0
