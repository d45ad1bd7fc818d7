"""The ``flatwm`` command line. Subcommands arrive with the agents, sweeps and reports."""

from __future__ import annotations

import argparse
import platform
from collections.abc import Sequence

import flatwm


def _version_text() -> str:
    import torch

    return f"flatwm {flatwm.__version__} (torch {torch.__version__}, python {platform.python_version()})"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flatwm",
        description=(
            "Sharpness-aware world-model training for model-based RL: SAM on the dynamics loss "
            "of TD-MPC2 and TWISTER, with Hessian and sharpness diagnostics."
        ),
        epilog="Library use: `from flatwm.optim import SAM, sam_objective`; see the README's quick start.",
    )
    parser.add_argument("--version", action="version", version=_version_text())
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    parser.parse_args(argv)
    parser.print_help()
    return 0
