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
            assert json.loads((r.run_dir / "meta.json").read_text())["complete"] is True
    status = json.loads((tmp_path / "tiny" / "status.json").read_text())
    assert sorted(s["status"] for s in status) == ["complete", "complete", "failed", "failed"]
    assert len(seen) == 4

    # a second invocation skips what is complete; a run interrupted after a checkpoint resumes
    good = [r for r in runs if r.task == SHORT_TASK]
    interrupted = good[0]
    stamp = (interrupted.run_dir / "eval.csv").read_text()
    interrupt_after_checkpoint(interrupted, monkeypatch, at_update=120)
    assert json.loads((interrupted.run_dir / "meta.json").read_text())["complete"] is False
    again = run_local(good, workers=1, threads_per_run=1)
    assert sorted(o.status for o in again) == ["complete", "skipped"]
    assert (interrupted.run_dir / "eval.csv").read_text().split("\n")[0] == stamp.split("\n")[0]
    assert checkpoint.load(interrupted.run_dir / checkpoint.CHECKPOINT)["loop"]["complete"]


def test_a_sweep_stopped_by_sigterm_checkpoints_its_running_run_and_a_rerun_ends_as_if_uninterrupted(
    tmp_path: Path,
) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    import torch
    from tiny import rows

    from flatwm.train.run import train

    spec = {
        "name": "preempted",
        "agent": "tdmpc2",
        "tasks": [SHORT_TASK],
        "seeds": [1, 2],
        "variants": [{"name": "base", "overrides": {"sam.rho": 0.0}}],
        "overrides": {**TINY, "checkpoint_freq": 0},  # nothing but the preemption's checkpoint to resume from
    }
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    runs = expand(spec, tmp_path / "out")
    cmd = [sys.executable, "-m", "flatwm", "sweep", str(path), "--out", str(tmp_path / "out"), "--workers", "1"]
    cmd += ["--threads", "1", "--progress-every", "0"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), *sys.path])}
    sweep = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = runs[0].run_dir / "train.csv"
    try:
        deadline = time.monotonic() + 240
        while not (first.exists() and rows(first)):  # the seeding episode is logged: learning has begun
            assert sweep.poll() is None and time.monotonic() < deadline, sweep.communicate()
            time.sleep(0.2)
        sweep.send_signal(signal.SIGTERM)
        out, err = sweep.communicate(timeout=120)
    finally:
        if sweep.poll() is None:
            sweep.kill()
    assert sweep.returncode == 130, err
    record = json.loads((runs[0].run_dir / "preempted.json").read_text())
    saved = checkpoint.load(runs[0].run_dir / checkpoint.CHECKPOINT)
    assert record["signal"] == "SIGTERM" and saved["loop"]["step"] == record["step"] and not saved["loop"]["complete"]
    status = {s["id"]: s for s in json.loads((tmp_path / "out" / "preempted" / "status.json").read_text())}
    assert status[runs[0].id]["status"] == status[runs[1].id]["status"] == "stopped"
    assert "preempted by SIGTERM" in status[runs[0].id]["error"]
    assert not runs[1].run_dir.exists()

    again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    whole = train(dataclasses.replace(runs[0].config(), run_dir=str(tmp_path / "whole"), threads=1))
    for name in ("eval.csv", "train.csv", "value_error.csv"):
        assert rows(runs[0].run_dir / name) == rows(whole / name), name
    wa = checkpoint.load(whole / checkpoint.CHECKPOINT)["agent"]["model"]
    wb = checkpoint.load(runs[0].run_dir / checkpoint.CHECKPOINT)["agent"]["model"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
