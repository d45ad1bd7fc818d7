"""Sweeps run for real: a tiny 2 x 2 grid through the local pool (through a local Ray:
test_sweep_ray.py, a module of its own so that pytest-xdist can run the two side by side).

The good runs train on the 50-step Pendulum of tests/integration/tiny.py (imported by each worker
through env.import=tiny): the sweep's machinery, not an environment, is under test here."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

pytest.importorskip("dm_control")

from tiny import SHORT_TASK, TINY_SHORT  # noqa: E402

from flatwm.agents.tdmpc2 import TDMPC2Agent  # noqa: E402
from flatwm.experiments import expand  # noqa: E402
from flatwm.experiments.local import execute, progress_table, run_local, run_state  # noqa: E402
from flatwm.experiments.spec import Run  # noqa: E402
from flatwm.train import checkpoint  # noqa: E402

# 50 random steps, a burst of 50 updates, then 100 steps each with an update; a checkpoint at step 100
TINY = {**TINY_SHORT, "eval_freq": 100, "eval_episodes": 1, "checkpoint_freq": 100}
SPEC = {
    "name": "tiny",
    "agent": "tdmpc2",
    # the second task does not exist: its runs fail when they start, and must not stop the others
    "tasks": [SHORT_TASK, "dmc/no-such-task"],
    "seeds": [1],
    "variants": [{"name": "base", "overrides": {"sam.rho": 0.0}}, {"name": "sam", "overrides": {"sam.rho": 1e-3}}],
    "overrides": TINY,
}


def interrupt_after_checkpoint(run: Run, monkeypatch: pytest.MonkeyPatch, at_update: int) -> None:
    """Run ``run`` afresh in this process and kill it at its ``at_update``-th update, after its
    step-100 checkpoint: it is left resumable."""
    for name in list(run.run_dir.iterdir()):
        name.unlink()
    calls = {"n": 0}
    original = TDMPC2Agent.update

    def dies(self: TDMPC2Agent, batch: dict) -> dict:
        calls["n"] += 1
        if calls["n"] == at_update:
            raise KeyboardInterrupt("killed")
        return original(self, batch)

    monkeypatch.setattr(TDMPC2Agent, "update", dies)
    with pytest.raises(KeyboardInterrupt):
        execute(dataclasses.replace(run, overrides={**run.overrides, "threads": 1}), 0)
    monkeypatch.setattr(TDMPC2Agent, "update", original)
    assert run_state(run) == "resumable"


def test_local_sweep_isolates_failures_skips_and_resumes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    runs = expand(SPEC, tmp_path)
    seen: list[tuple[str, str]] = []
    tables: list[str] = []
    steps = {r.id: r.config().steps for r in runs}
    outcomes = run_local(
        runs,
        workers=2,
        threads_per_run=1,
        retries=1,
        report=lambda o, d, t: seen.append((o.run.task, o.status)),
        progress=lambda finished: tables.append(progress_table(runs, finished, steps)),
        every=1.0,
    )
    # the live table: every unfinished run with its step out of its budget
    # (the first table: it comes before any run finished, whatever the order the workers end in)
    assert tables and tables[0].startswith("progress: ") and SHORT_TASK in tables[0]
    assert f"/{steps[runs[0].id]:<9d}" in tables[0]
    by_task = {}
    for o in outcomes:
        by_task.setdefault(o.run.task, []).append(o)
    assert [o.status for o in by_task[SHORT_TASK]] == ["complete", "complete"]
    assert all(
        o.status == "failed" and o.attempts == 2 and "unknown task" in o.error for o in by_task["dmc/no-such-task"]
    )
    for r in runs:
        if r.task == "dmc/no-such-task":
            assert "unknown task 'dmc/no-such-task'" in (r.run_dir / "failure.txt").read_text()
        else:
            assert run_state(r) == "complete" and (r.run_dir / "eval.csv").exists()
    status = json.loads((tmp_path / "tiny" / "status.json").read_text())
    assert sorted(s["status"] for s in status) == ["complete", "complete", "failed", "failed"]
    assert len(seen) == 4

    # a second invocation skips what is complete; a run interrupted after a checkpoint resumes
    good = [r for r in runs if r.task == SHORT_TASK]
    interrupted = good[0]
    stamp = (interrupted.run_dir / "eval.csv").read_text()
    interrupt_after_checkpoint(interrupted, monkeypatch, at_update=120)
    again = run_local(good, workers=1, threads_per_run=1)
    assert sorted(o.status for o in again) == ["complete", "skipped"]
    assert (interrupted.run_dir / "eval.csv").read_text().split("\n")[0] == stamp.split("\n")[0]
    assert checkpoint.load(interrupted.run_dir / checkpoint.CHECKPOINT)["loop"]["complete"]
