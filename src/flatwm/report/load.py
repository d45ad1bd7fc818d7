"""Read run directories (from anywhere) into records a report can aggregate."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from flatwm.train.logging import read_rows

# each agent's default sam.target, the paper's setting for it
DEFAULT_TARGETS = {"tdmpc2": "dynamics", "twister": "dynamics"}
T = TypeVar("T")


@dataclass
class RunRecord:
    run_dir: Path
    agent: str
    task: str
    seed: int
    sam: dict[str, Any]
    evals: dict[int, float]  # step -> mean evaluation return
    value_errors: list[dict[str, float]] = field(default_factory=list)
    steps: int = 0  # the budget
    last_step: int = 0  # the last step train.csv logged
    steps_per_second: float | None = None  # at that step, over the whole run so far

    @property
    def finished(self) -> bool:
        return self.last_step >= self.steps > 0

    @property
    def method(self) -> str:
        """The paper's method names: ``tdmpc2`` (no SAM) and ``tdmpc2_sam``, ``twister`` and
        ``twister_sam``; SAM on another target than the agent's default is named after it
        (``tdmpc2_sam[policy]``, ``twister_sam[world_model]``)."""
        if not self.sam.get("rho"):
            return self.agent
        default = DEFAULT_TARGETS.get(self.agent, "dynamics")
        target = self.sam.get("target", default)
        return f"{self.agent}_sam" + ("" if target == default else f"[{target}]")


def _rows(path: Path) -> list[dict[str, str]]:
    return read_rows(path)


def find_run_dirs(paths: list[Path]) -> list[Path]:
    found: list[Path] = []
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"no such run directory or folder: {p}")
        found += [p] if (p / "config.json").exists() else sorted(c.parent for c in p.rglob("config.json"))
    if not found:
        raise FileNotFoundError(f"no run directories (with config.json) in {[str(p) for p in paths]}")
    return sorted(set(found))


class RunError(ValueError):
    """A run directory that cannot be read; the message names the file and the problem."""


def parse_file(path: Path, read: Callable[[Path], T]) -> T:
    """``read(path)``, its errors turned into a :class:`RunError` naming ``path``."""
    try:
        return read(path)
    except KeyError as err:
        raise RunError(f"{path}: no {err} column or key") from None
    except (OSError, ValueError, TypeError) as err:
        raise RunError(f"{path}: {err}") from None


def _config(path: Path) -> dict[str, Any]:
    cfg = json.loads(path.read_text())
    sam = cfg.get("sam", {})
    if not isinstance(sam, dict):
        raise TypeError(f"'sam' is {sam!r}, not a mapping")
    return {
        "agent": str(cfg["agent"]),
        "task": str(cfg["task"]),
        "seed": int(cfg["seed"]),
        "sam": dict(sam),
        "steps": int(cfg.get("steps", 0)),
    }


def _last_train_row(path: Path) -> tuple[int, float | None]:
    rows = _rows(path)
    last = rows[-1] if rows else {}
    return int(last.get("step") or 0), float(last["steps_per_second"]) if last.get("steps_per_second") else None


def load_run(run_dir: Path) -> RunRecord:
    """One run directory; raises :class:`RunError` naming the file it cannot read."""
    cfg = parse_file(run_dir / "config.json", _config)
    evals = parse_file(run_dir / "eval.csv", lambda p: {int(r["step"]): float(r["episode_reward"]) for r in _rows(p)})
    # a column added by a later flatwm is empty in the rows a run logged before it was resumed with it
    values = parse_file(
        run_dir / "value_error.csv", lambda p: [{k: float(v) for k, v in r.items() if v != ""} for r in _rows(p)]
    )
    last_step, speed = parse_file(run_dir / "train.csv", _last_train_row)
    return RunRecord(
        run_dir,
        cfg["agent"],
        cfg["task"],
        cfg["seed"],
        cfg["sam"],
        evals,
        values,
        steps=cfg["steps"],
        last_step=last_step,
        steps_per_second=speed,
    )


def load_runs(paths: list[Path], skip: Callable[[Path, str], None] | None = None) -> list[RunRecord]:
    """Every run directory in or below ``paths``. One that cannot be read raises
    :class:`RunError`, or, given ``skip``, is left out and passed to it with the problem."""
    records = []
    for run_dir in find_run_dirs(paths):
        try:
            records.append(load_run(run_dir))
        except RunError as err:
            if skip is None:
                raise
            skip(run_dir, str(err))
    return records
