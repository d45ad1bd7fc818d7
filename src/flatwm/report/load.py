"""Read run directories (from anywhere) into records a report can aggregate."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# each agent's default sam.target, the paper's setting for it
DEFAULT_TARGETS = {"tdmpc2": "dynamics", "twister": "dynamics"}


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
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def find_run_dirs(paths: list[Path]) -> list[Path]:
    found: list[Path] = []
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"no such run directory or folder: {p}")
        found += [p] if (p / "config.json").exists() else sorted(c.parent for c in p.rglob("config.json"))
    if not found:
        raise FileNotFoundError(f"no run directories (with config.json) in {[str(p) for p in paths]}")
    return sorted(set(found))


def load_runs(paths: list[Path]) -> list[RunRecord]:
    records = []
    for run_dir in find_run_dirs(paths):
        cfg = json.loads((run_dir / "config.json").read_text())
        evals = {int(r["step"]): float(r["episode_reward"]) for r in _rows(run_dir / "eval.csv")}
        values = [{k: float(v) for k, v in r.items()} for r in _rows(run_dir / "value_error.csv")]
        train = _rows(run_dir / "train.csv")
        last = train[-1] if train else {}
        records.append(
            RunRecord(
                run_dir,
                cfg["agent"],
                cfg["task"],
                int(cfg["seed"]),
                dict(cfg.get("sam", {})),
                evals,
                values,
                steps=int(cfg.get("steps", 0)),
                last_step=int(last.get("step") or 0),
                steps_per_second=float(last["steps_per_second"]) if last.get("steps_per_second") else None,
            )
        )
    return records
