"""TD-MPC2 trained for real on dm_control (and Gymnasium) at tiny sizes: files, determinism, resume."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("dm_control")

from tiny import TINY_TDMPC2  # noqa: E402

from flatwm.agents.tdmpc2 import TDMPC2Agent, TDMPC2Config  # noqa: E402
from flatwm.config import build  # noqa: E402
from flatwm.train import checkpoint  # noqa: E402
from flatwm.train.run import train  # noqa: E402

TINY = {
    **TINY_TDMPC2,
    "task": "dmc/cartpole-swingup",
    "eval_freq": 1000,
    "eval_episodes": 1,
    "checkpoint_freq": 500,
    "threads": 1,
}
CLOCK = {"elapsed_time", "steps_per_second"}


def config(run_dir: Path, **overrides) -> TDMPC2Config:
    return build(TDMPC2Config, {**TINY, "run_dir": str(run_dir), **overrides})


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return [{k: v for k, v in row.items() if k not in CLOCK} for row in csv.DictReader(f)]


def final_weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return checkpoint.load(run_dir / checkpoint.CHECKPOINT)["agent"]["model"]


# SAM off and on (the paper's target) in the default suite; the other targets and modes, whose
# updates tests/unit/test_tdmpc2_update.py checks against a naive SAM, train here in make test-slow
SAM_VARIANTS = [
    {"sam.rho": 0.0},
    {"sam.rho": 1e-3, "sam.target": "dynamics"},
    *(
        pytest.param(v, marks=pytest.mark.slow)
        for v in (
            {"sam.rho": 1e-3, "sam.target": "dynamics+encoder"},
            {"sam.rho": 1e-3, "sam.target": "reward_value"},
            {"sam.rho": 1e-3, "sam.target": "policy"},
            {"sam.rho": 1e-3, "sam.target": "world_model"},
            {"sam.rho": 1e-3, "sam.target": "dynamics", "sam.mode": "full", "sam.adaptive": True, "sam.every": 2},
        )
    ),
]


@pytest.mark.parametrize("variant", SAM_VARIANTS, ids=lambda v: "-".join(f"{k}={x}" for k, x in v.items()))
def test_smoke_training_writes_every_file(tmp_path: Path, variant: dict) -> None:
    run_dir = train(config(tmp_path / "run", **variant))
    for name in ("config.json", "meta.json", "eval.csv", "train.csv", "value_error.csv", "checkpoint.pt"):
        assert (run_dir / name).exists(), name
    evals = rows(run_dir / "eval.csv")
    assert [r["step"] for r in evals] == ["0", "1000"]
    assert all(float(r["episode_reward"]) >= 0 and r["seed"] == "1" for r in evals)
    train_rows = rows(run_dir / "train.csv")
    assert train_rows and float(train_rows[-1]["consistency_loss"]) >= 0
    sam_on = variant["sam.rho"] > 0
    assert ("sam/perturbation_norm" in train_rows[-1]) == sam_on
    values = rows(run_dir / "value_error.csv")
    assert len(values) == 2 and all(
        abs(float(v["v_hat"]) - float(v["v_mc"])) == pytest.approx(float(v["abs_error"])) for v in values
    )
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["sam"]["rho"] == variant["sam.rho"] and saved["sam"]["target"] == variant.get("sam.target", "dynamics")
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["device"] == "cpu" and meta["packages"]["torch"] and meta["description"]["parameters"]["total"] > 0
    state = checkpoint.load(run_dir / checkpoint.CHECKPOINT)
    assert state["loop"]["complete"] and state["loop"]["step"] == 1001


def test_same_seed_same_run(tmp_path: Path) -> None:
    a = train(config(tmp_path / "a"))
    b = train(config(tmp_path / "b"))
    assert rows(a / "eval.csv") == rows(b / "eval.csv")
    wa, wb = final_weights(a), final_weights(b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    c = train(config(tmp_path / "c", seed=2))
    assert rows(c / "eval.csv") != rows(a / "eval.csv")


def test_killed_run_resumes_to_the_same_result(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    settings = {"steps": 1100, "checkpoint_freq": 500, "eval_freq": 500}
    whole = train(config(tmp_path / "whole", **settings))

    calls = {"n": 0}
    original = TDMPC2Agent.update

    def dies(self: TDMPC2Agent, batch: dict) -> dict:
        calls["n"] += 1
        if calls["n"] == 650:  # step 650: after the checkpoint at step 500 and its evaluation
            raise KeyboardInterrupt("killed")
        return original(self, batch)

    monkeypatch.setattr(TDMPC2Agent, "update", dies)
    with pytest.raises(KeyboardInterrupt):
        train(config(tmp_path / "cut", **settings))
    monkeypatch.setattr(TDMPC2Agent, "update", original)
    cut = tmp_path / "cut"
    assert checkpoint.load(cut / checkpoint.CHECKPOINT)["loop"]["step"] == 500
    assert [r["step"] for r in rows(cut / "eval.csv")] == ["0", "500"]  # written after the checkpoint

    with pytest.raises(FileExistsError, match="resume=true"):
        train(config(cut, **settings))
    train(config(cut, resume=True, **settings))
    assert rows(cut / "eval.csv") == rows(whole / "eval.csv")
    assert rows(cut / "value_error.csv") == rows(whole / "value_error.csv")
    assert rows(cut / "train.csv") == rows(whole / "train.csv")
    wa, wb = final_weights(whole), final_weights(cut)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    with pytest.raises(ValueError, match="differs from the checkpoint"):
        train(config(cut, resume=True, **{**settings, "lr": 1e-3}))


def test_gym_task_with_terminations_trains(tmp_path: Path) -> None:
    pytest.importorskip("gymnasium")
    run_dir = train(
        config(tmp_path / "gym", task="gym/Pendulum-v1", seed_steps=200, steps=400, eval_freq=200, checkpoint_freq=0)
    )
    assert [r["step"] for r in rows(run_dir / "eval.csv")] == ["0", "200", "400"]
    assert "termination_loss" in rows(run_dir / "train.csv")[-1]  # episodic=auto: gym tasks may terminate


def test_cli_describe_eval_and_errors(tmp_path: Path) -> None:
    def flatwm(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "flatwm", *args], capture_output=True, text=True, timeout=600)

    out = flatwm("describe", "agent=tdmpc2", "task=dmc/dog-run", "model_size=5")
    assert out.returncode == 0, out.stderr
    described = json.loads(out.stdout)
    assert (described["obs_dim"], described["action_dim"]) == (223, 38)
    assert described["parameters"]["total"] == 5_159_082 and described["mppi_iterations"] == 8

    run_dir = train(config(tmp_path / "run"))
    out = flatwm("eval", f"checkpoint={run_dir}", "eval_episodes=1")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["step"] == 1001 and len(result["value_error"]) == 1 and result["episode_length"] == 500

    for args, message in (
        (("train", "task=dmc/dog-rn"), "did you mean dmc/dog-run"),
        (("train", "agent=tdmpc3"), "unknown agent 'tdmpc3'"),
        (("train", "sam.target=encoder"), "sam.target must be one of"),
        (("eval",), "needs checkpoint=PATH"),
        (("train", f"run_dir={run_dir}", *[f"{k}={v}" for k, v in TINY.items()]), "already holds a run"),
    ):
        out = flatwm(*args)
        assert out.returncode == 2 and message in out.stderr, (args, out.stderr)
    assert checkpoint.load(run_dir / checkpoint.CHECKPOINT)["loop"]["complete"]  # nothing lost


def test_gym_task_needs_a_box_action_space() -> None:
    pytest.importorskip("gymnasium")
    from flatwm.envs import make

    with pytest.raises(ValueError, match=r"gym/CartPole-v1 has a Discrete action space"):
        make("gym/CartPole-v1", 0)
