"""flatwm diagnose on a real (tiny) TD-MPC2 run."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("dm_control")

from conftest import TINY_TDMPC2  # noqa: E402

from flatwm.agents.tdmpc2 import TDMPC2Config  # noqa: E402
from flatwm.config import build  # noqa: E402
from flatwm.diagnostics.run import diagnose_run, find_runs  # noqa: E402
from flatwm.train.run import train  # noqa: E402

TINY = {**TINY_TDMPC2, "task": "dmc/cartpole-swingup", "eval_freq": 500, "eval_episodes": 2, "threads": 1}


def test_diagnose_writes_the_sharpness_and_bound_of_a_run(tmp_path: Path) -> None:
    run_dir = train(build(TDMPC2Config, {**TINY, "run_dir": str(tmp_path / "sweep" / "a")}))
    before = (run_dir / "checkpoint.pt").read_bytes()
    r = diagnose_run(run_dir, batches=2, k=2, rho=0.05, slq=True)
    assert (run_dir / "checkpoint.pt").read_bytes() == before  # nothing written into the run's weights
    saved = json.loads((run_dir / "diagnostics.json").read_text())
    assert saved["lambda_max_mean"] == pytest.approx(r["lambda_max_mean"])
    assert all(e[0] >= e[1] for e in r["hessian_top_eigenvalues"]) and r["lambda_max_mean"] > 0
    assert r["lambda_max_mean"] == pytest.approx(sum(e[0] for e in r["hessian_top_eigenvalues"]) / 2)
    b = r["bound"]
    # capacity min(buffer_size, steps) = 1000 entries, as the official ring: the second episode
    # whole (501) and the last 499 of the first (all transitions, its reset overwritten)
    assert b["n"] == 999 and b["m_loss"] >= b["l_hat"] > 0
    assert b["value_error_bound_without_omega"] == pytest.approx(
        b["gamma"] / (1 - b["gamma"]) ** 2 * (b["l_hat"] + b["r1"] + math.sqrt(b["m_loss"] / b["n"]))
    )
    with (run_dir / "value_error.csv").open(newline="") as f:
        last = [float(row["abs_error"]) for row in csv.DictReader(f) if row["step"] == "1000"]
    assert r["measured_value_error"] == {"step": 1000, "mean_abs_error": pytest.approx(sum(last) / 2), "episodes": 2}
    assert len(r["slq"]["density"]) == 400 and (run_dir / "hessian_density.png").exists()

    no_buffer = train(build(TDMPC2Config, {**TINY, "save_buffer": False, "run_dir": str(tmp_path / "sweep" / "b")}))
    assert find_runs(tmp_path / "sweep") == [run_dir, no_buffer]
    with pytest.raises(ValueError, match="save_buffer=false"):
        diagnose_run(no_buffer)
    out = subprocess.run(
        [sys.executable, "-m", "flatwm", "diagnose", str(run_dir), "--batches", "1", "--k", "1"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert (
        out.returncode == 0 and "lambda_max" in out.stdout and "wrote diagnostics.json in 1 run directory" in out.stdout
    )
