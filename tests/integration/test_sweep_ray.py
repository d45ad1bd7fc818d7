"""The tiny 2 x 2 grid of test_sweep.py through a local Ray."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

pytest.importorskip("dm_control")

from test_sweep import SHORT_TASK, SPEC, TINY, interrupt_after_checkpoint  # noqa: E402

from flatwm.experiments import expand  # noqa: E402
from flatwm.train import checkpoint  # noqa: E402

INTEGRATION = Path(__file__).resolve().parent  # where tiny.py is, for Ray's workers


def test_ray_sweep_isolates_failures_skips_and_resumes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("ray")
    from flatwm.experiments.ray import run_ray

    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(INTEGRATION), os.environ.get("PYTHONPATH", "")]))
    spec = {**SPEC, "overrides": {**TINY, "steps": 120, "eval_freq": 100}}
    runs = expand(spec, tmp_path)
    outcomes = run_ray(runs, threads_per_run=1, retries=0)
    status = {o.run.id: o.status for o in outcomes}
    good = [r for r in runs if r.task == SHORT_TASK]
    assert [status[r.id] for r in good] == ["complete", "complete"]  # the failing runs stopped nothing
    for r in runs:
        if r.task == "dmc/no-such-task":
            assert status[r.id] == "failed" and "unknown task" in (r.run_dir / "failure.txt").read_text()

    # a run killed after its step-100 checkpoint; the second invocation resumes it, skips the other
    interrupted = good[0]
    interrupt_after_checkpoint(interrupted, monkeypatch, at_update=110)
    again = {o.run.id: o.status for o in run_ray(good, threads_per_run=1)}
    assert again == {good[0].id: "complete", good[1].id: "skipped"}
    assert checkpoint.load(interrupted.run_dir / checkpoint.CHECKPOINT)["loop"]["complete"]
