"""The sweep as a supervisor, with real faults: a SIGKILLed worker, SIGINT and SIGTERM to the
sweep, and a SIGKILLed sweep. A worker is made to die or hang by ``env.import`` of a module
written here, which the worker imports when it makes the run's environment."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("dm_control")

from tiny import TINY_TDMPC2  # noqa: E402

from flatwm.experiments import expand  # noqa: E402
from flatwm.experiments.local import run_local  # noqa: E402

# kills the process importing it, unless it is the test's own (the supervisor)
KILLER = "import os, signal\nif str(os.getpid()) != os.environ['FLATWM_TEST_MAIN']:\n    os.kill(os.getpid(), signal.SIGKILL)\n"
# records the pid of the worker importing it, then hangs as a long run would
SLEEPER = (
    "import os, pathlib, time\n"
    "pathlib.Path(os.environ['FLATWM_TEST_PIDS'], str(os.getpid())).touch()\n"
    "time.sleep(600)\n"
)
TINY = {**TINY_TDMPC2, "eval_freq": 500, "eval_episodes": 1, "steps": 600, "seed_steps": 500}


def spec(variants: list[dict], seeds: list[int]) -> dict:
    return {
        "name": "faults",
        "agent": "tdmpc2",
        "tasks": ["dmc/cartpole-swingup"],
        "seeds": seeds,
        "variants": variants,
        "overrides": TINY,
    }


# the worker of this run is SIGKILLed as it makes the environment
DIES = {"name": "dies", "overrides": {"env_import": "flatwm_test_killer"}}
# this run fails in its own worker within seconds (a module that does not exist), with its failure.txt
FAILS = {"name": "fails", "overrides": {"env_import": "flatwm_test_no_such_module"}}


def alive(pid: int) -> bool:
    """Running, not a zombie (an orphan's zombie may linger unreaped in a container)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_a_killed_worker_fails_only_its_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "flatwm_test_killer.py").write_text(KILLER)
    monkeypatch.syspath_prepend(str(tmp_path))  # the spawned workers get this process's sys.path
    monkeypatch.setenv("FLATWM_TEST_MAIN", str(os.getpid()))
    # one worker: the run whose worker is killed goes first, the other waits behind it
    dies, after = expand(spec([DIES, FAILS], [1]), tmp_path)
    outcomes = {o.run.id: o for o in run_local([dies, after], workers=1, threads_per_run=1)}
    assert outcomes[dies.id].status == "failed" and "killed by SIGKILL" in outcomes[dies.id].error
    assert "killed by SIGKILL" in (dies.run_dir / "failure.txt").read_text()
    assert outcomes[after.id].status == "failed"
    assert "cannot import 'flatwm_test_no_such_module'" in (after.run_dir / "failure.txt").read_text()
    status = {s["id"]: s["error"] for s in json.loads((tmp_path / "faults" / "status.json").read_text())}
    assert "killed by SIGKILL" in status[dies.id] and "flatwm_test_no_such_module" in status[after.id]


def start_sweep(tmp_path: Path, seeds: list[int]) -> tuple[subprocess.Popen, Path, list]:
    """``flatwm sweep`` in a process of its own, one worker, its first run hanging in the worker."""
    (tmp_path / "flatwm_test_sleeper.py").write_text(SLEEPER)
    pids = tmp_path / "pids"
    pids.mkdir()
    path = tmp_path / "faults.json"
    s = spec([{"name": "hangs", "overrides": {"env_import": "flatwm_test_sleeper"}}], seeds)
    path.write_text(json.dumps(s))
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path]),
        "FLATWM_TEST_PIDS": str(pids),
        "OMP_NUM_THREADS": "1",
    }
    cmd = [sys.executable, "-m", "flatwm", "sweep", str(path), "--out", str(tmp_path / "out"), "--workers", "1"]
    sweep = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not list(pids.iterdir()):
        assert sweep.poll() is None and time.monotonic() < deadline, sweep.communicate()
        time.sleep(0.2)
    return sweep, pids, expand(s, tmp_path / "out")


def kill_leftovers(pids: Path) -> None:
    for p in pids.iterdir():  # only the workers this test started
        if alive(int(p.name)):
            os.kill(int(p.name), signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_sweep_and_its_workers(tmp_path: Path, sig: signal.Signals) -> None:
    sweep, pids, runs = start_sweep(tmp_path, [1, 2])
    try:
        sweep.send_signal(sig)
        out, err = sweep.communicate(timeout=120)
        (worker,) = (int(p.name) for p in pids.iterdir())
        assert sweep.returncode == 130, err
        assert out.strip().splitlines()[-1] == (
            "sweep stopped: 0 of 2 runs complete; 0 failed (tracebacks in failure.txt); "
            "2 stopped (run the sweep again to go on)"
        )
        assert "Traceback" not in err
        status = json.loads((tmp_path / "out" / "faults" / "status.json").read_text())
        assert {s["status"] for s in status} == {"stopped"}
        assert {s["error"] for s in status} == {
            f"stopped by {sig.name} while running",
            f"stopped by {sig.name} before it started",
        }
        assert not runs[1].run_dir.exists()  # the queued run never started
        assert not alive(worker)
    finally:
        if sweep.poll() is None:
            sweep.kill()
        kill_leftovers(pids)


@pytest.mark.slow
def test_no_worker_outlives_a_killed_sweep(tmp_path: Path) -> None:
    sweep, pids, _ = start_sweep(tmp_path, [1, 2])
    try:
        sweep.kill()
        sweep.communicate(timeout=60)
        (worker,) = (int(p.name) for p in pids.iterdir())
        deadline = time.monotonic() + 30
        while alive(worker) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not alive(worker)
    finally:
        kill_leftovers(pids)


@pytest.mark.slow
def test_a_killed_ray_worker_fails_only_its_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("ray")
    from flatwm.experiments.ray import run_ray

    (tmp_path / "flatwm_test_killer.py").write_text(KILLER)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("FLATWM_TEST_MAIN", str(os.getpid()))
    dies, after = expand(spec([DIES, FAILS], [1]), tmp_path)
    outcomes = {o.run.id: o for o in run_ray([dies, after], threads_per_run=1)}
    assert outcomes[dies.id].status == "failed" and "died" in (dies.run_dir / "failure.txt").read_text()
    assert outcomes[after.id].status == "failed"
    assert "cannot import 'flatwm_test_no_such_module'" in (after.run_dir / "failure.txt").read_text()
