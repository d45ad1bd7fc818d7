"""The ``flatwm`` command line: the parser and the dispatch (the commands are in ``runs`` and ``studies``).

flatwm train agent=tdmpc2 task=dmc/dog-run steps=... sam.rho=2.5e-5
flatwm eval checkpoint=runs/.../checkpoint.pt [eval_episodes=10]
flatwm describe agent=tdmpc2 task=dmc/dog-run model_size=5
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from flatwm.cli.common import _config, _version_text
from flatwm.cli.runs import COMMANDS, keys_help
from flatwm.cli.studies import cmd_diagnose, cmd_report, cmd_sweep
from flatwm.config import ConfigError

__all__ = ["_config", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flatwm",
        description=(
            "Sharpness-aware world-model training for model-based RL: SAM on the dynamics loss "
            "of TD-MPC2, with Hessian and sharpness diagnostics."
        ),
        epilog="Library use: `from flatwm import sam_backward, sam_objective, SAM`; see docs/api.md.",
    )
    parser.add_argument("--version", action="version", version=_version_text())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sweep = sub.add_parser("sweep", help="run a sweep spec (YAML): flatwm sweep SPEC [--dry-run]")
    sweep.add_argument("spec", help="the sweep spec, e.g. experiments/cpu-mini.yaml")
    sweep.add_argument("--out", default="runs", help="where the sweep's run directories go (default: runs)")
    sweep.add_argument("--dry-run", action="store_true", help="list the runs and their state, run nothing")
    sweep.add_argument("--engine", choices=["local", "ray"], default="local", help="a local process pool, or Ray")
    sweep.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    sweep.add_argument("--workers", type=int, default=0, help="local runs at once (default: cores / threads)")
    sweep.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (CPUs) per run; 0: torch's default, -1: follow the free cores (local only)",
    )
    sweep.add_argument("--gpus", type=float, default=0.0, help="GPUs per run (Ray)")
    sweep.add_argument("--retries", type=int, default=0, help="further attempts for a failing run")
    sweep.add_argument(
        "--grace",
        type=float,
        default=None,
        help="on SIGTERM or SIGINT, seconds each running run gets to checkpoint before it is killed "
        "(default 25: under SLURM's KillWait, 30 s; keep it under your scheduler's)",
    )
    sweep.add_argument(
        "--progress-every", type=float, default=60.0, help="seconds between live progress tables (0: none)"
    )
    diagnose = sub.add_parser(
        "diagnose", help="Hessian spectrum, sharpness and value-error bound of runs: flatwm diagnose RUN_OR_SWEEP"
    )
    diagnose.add_argument("path", help="a run directory, or a folder of runs (a sweep's)")
    diagnose.add_argument(
        "--checkpoint",
        default="checkpoint.pt",
        help="which checkpoint of each run: checkpoint.pt (the last), or a copy keep_checkpoints kept, "
        "checkpoint_<step>.pt (written to diagnostics_<step>.json)",
    )
    diagnose.add_argument(
        "--splits",
        default="train",
        help="comma-separated data splits to measure on: train (what the run trained on), common",
    )
    diagnose.add_argument(
        "--common",
        default="auto",
        help="folder of the common held-out datasets, one file per task, collected there when missing (auto: PATH/common)",
    )
    diagnose.add_argument("--common-episodes", type=int, default=2, help="episodes a new common dataset collects")
    diagnose.add_argument("--common-seed", type=int, default=0, help="seed of a new common dataset's env and actions")
    diagnose.add_argument("--k", type=int, default=3, help="how many top Hessian eigenvalues")
    diagnose.add_argument(
        "--rho",
        type=float,
        action="append",
        default=[],
        help="a radius for R1 (repeatable): each split's R1 at radius 0 and at these, the same for every run; "
        "Theorem 1's terms also at the run's own training radius",
    )
    diagnose.add_argument(
        "--theorem-episodes", type=int, default=1, help="fresh greedy episodes for Theorem 1's terms (0: none)"
    )
    diagnose.add_argument(
        "--spread-batches", type=int, default=8, help="batches, evenly spaced, whose own lambda_max gives the spread"
    )
    diagnose.add_argument("--seed", type=int, default=0, help="seed of those episodes and of the Lanczos starts")
    diagnose.add_argument("--max-iter", type=int, default=100, help="Lanczos steps (Hessian-vector products) at most")
    diagnose.add_argument(
        "--slq", action="store_true", help="also the eigenvalue density (stochastic Lanczos quadrature) and its plot"
    )
    diagnose.add_argument(
        "--open-loop",
        type=int,
        default=16,
        help="TD-MPC2: the open-loop latent and reward errors for k = 1..K on each split (0: none)",
    )
    diagnose.add_argument(
        "--open-loop-windows", type=int, default=1024, help="windows of K steps, spread evenly, they are measured on"
    )
    report = sub.add_parser("report", help="tables and figures over run directories: flatwm report RUNS... --out DIR")
    report.add_argument("runs", nargs="+", help="run directories, or folders of them (a sweep's)")
    report.add_argument("--out", default="report", help="where report.md and its figures go")
    report.add_argument(
        "--step", type=int, default=None, help="compare at this evaluation step (default: the last common one)"
    )
    report.add_argument(
        "--treated", default="", help="the method tested for improvement (default: <agent>_sam, e.g. tdmpc2_sam)"
    )
    report.add_argument("--control", default="", help="the baseline (default: the runs' agent, e.g. tdmpc2)")
    report.add_argument(
        "--offline",
        action="store_true",
        help="report offline-study runs (flatwm offline): each radius against radius 0",
    )
    report.add_argument(
        "--sam-cost",
        type=float,
        default=None,
        help="one SAM step's cost in plain ones, for the equal-compute comparisons: with --offline an update "
        "(default: the offline shapes' measured ratio, flatwm.report.offline.SAM_COST), else an online step, act "
        "and update (default: the runs' own wall time per step, medians over runs)",
    )
    for name, (_, text) in COMMANDS.items():
        p = sub.add_parser(name, help=text, description=text, add_help=False)
        p.add_argument("-h", "--help", action="store_true", help="show the keys this command takes")
        p.add_argument("overrides", nargs="*", metavar="key=value")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return _dispatch(argv)
    except BrokenPipeError:  # the reader went away (flatwm sweep SPEC --dry-run | head)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 0


def _dispatch(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if args.command in ("sweep", "diagnose", "report"):
        handler = {"sweep": cmd_sweep, "diagnose": cmd_diagnose, "report": cmd_report}[args.command]
        try:
            return handler(args)
        except (ConfigError, ValueError, KeyError, OSError, ImportError) as err:  # OSError: a full disk, ...
            print(f"flatwm {args.command}: error: {err}", file=sys.stderr)
            return 2
    if args.help:
        print(COMMANDS[args.command][1])
        print(keys_help(args.command, args.overrides))
        return 0
    try:
        return COMMANDS[args.command][0](args.overrides)
    except (ConfigError, ValueError, KeyError, OSError, ImportError) as err:  # OSError: unwritable, vanished
        print(f"flatwm {args.command}: error: {err}", file=sys.stderr)
        return 2
