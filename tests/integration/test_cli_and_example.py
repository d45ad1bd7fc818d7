"""The console command and the quick start run as a user would run them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import flatwm
from flatwm.cli import main

ROOT = Path(__file__).resolve().parents[2]


def test_version_and_help(capsys) -> None:
    out = subprocess.run([sys.executable, "-m", "flatwm", "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.startswith(f"flatwm {flatwm.__version__} (torch ")
    assert main([]) == 0
    assert "usage: flatwm" in capsys.readouterr().out


def test_unknown_option_is_refused() -> None:
    out = subprocess.run([sys.executable, "-m", "flatwm", "--bogus"], capture_output=True, text=True)
    assert out.returncode == 2 and "unrecognized arguments: --bogus" in out.stderr


def test_quickstart_runs_and_reports_both_models() -> None:
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "quickstart.py"), "--steps", "20"],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    rows = out.stdout.strip().splitlines()
    assert rows[1].startswith("adam") and rows[2].startswith("sam 0.05"), out.stdout
    for row in rows[1:]:
        eigenvalues = row[row.index("[") + 1 : row.index("]")].split(",")
        assert len(eigenvalues) == 3 and all(float(e) > 0 for e in eigenvalues)


def test_bench_command_writes_its_json(tmp_path: Path) -> None:
    out = tmp_path / "tdmpc2.json"
    args = ["bench", "tdmpc2", "task=dmc/cartpole-swingup", "model_size=1", "batch_size=16", "repeats=1", "warmup=0"]
    assert main([*args, f"out={out}"]) == 0
    import json

    result = json.loads(out.read_text())
    assert set(result["timings"]) == {"update_off", "update_term", "update_full", "act"}
    assert result["parameters"] == 1_198_257 and result["term_over_off"] > 0
    assert main(["bench", "nope"]) == 2
    pytest.importorskip("ale_py")
    out = tmp_path / "twister.json"
    assert main(["bench", "twister", "presets=tiny", "repeats=1", "warmup=0", f"out={out}"]) == 0
    tiny = json.loads(out.read_text())["presets"]["tiny"]
    assert set(tiny["timings"]) == {"update_off", "update_sam_world_model", "update_sam_dynamics", "act"}
    assert tiny["sam_dynamics_over_off"] > 0 and tiny["parameters"]["world_model"] > 0
