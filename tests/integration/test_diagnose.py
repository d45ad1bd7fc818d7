"""flatwm diagnose on a real (tiny) TD-MPC2 run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("dm_control")

import torch  # noqa: E402
from tiny import TINY_TDMPC2  # noqa: E402

from flatwm.agents.tdmpc2 import TDMPC2Config  # noqa: E402
from flatwm.config import build, from_dict  # noqa: E402
from flatwm.diagnostics.run import diagnose_run, find_runs  # noqa: E402
from flatwm.train import checkpoint  # noqa: E402
from flatwm.train.loop import evaluate  # noqa: E402
from flatwm.train.run import setup, train  # noqa: E402
from flatwm.train.seeding import set_seed  # noqa: E402

TINY = {**TINY_TDMPC2, "task": "dmc/cartpole-swingup", "eval_freq": 500, "eval_episodes": 2, "threads": 1}


# about five minutes on 2 cores (two trainings, Lanczos on two splits, a planned episode, the CLI
# again): make test-slow. The maths it relies on is checked exactly in tests/unit/test_diagnostics*.py
@pytest.mark.slow
def test_diagnose_measures_named_splits_and_theorem_1_terms(tmp_path: Path) -> None:
    # two episodes in the replay (capacity 1010): the first drawn by 999 + 11 updates' worth, the
    # second, filed at step 1000, only by the last 11
    overrides = {**TINY, "steps": 1010, "sam.rho": 2.5e-5}
    run_dir = train(build(TDMPC2Config, {**overrides, "run_dir": str(tmp_path / "sweep" / "a")}))
    before = (run_dir / "checkpoint.pt").read_bytes()
    common = tmp_path / "sweep" / "common"
    r = diagnose_run(
        run_dir, splits=("train", "common"), common=common, k=2, radii=(0.05,), max_iter=30, theorem_episodes=1
    )
    assert (run_dir / "checkpoint.pt").read_bytes() == before  # nothing written into the run's weights
    assert json.loads((run_dir / "diagnostics.json").read_text())["splits"]["train"]["lambda_max"] == pytest.approx(
        r["splits"]["train"]["lambda_max"]
    )
    train_split = r["splits"]["train"]
    assert train_split["episodes"] == 2 and train_split["dropped_episodes"] == 0 and train_split["updates"] == 1010
    assert train_split["draws_per_window"] == pytest.approx([999 / 498 + 11 / 996, 11 / 996])
    assert train_split["windows"] == 996 and train_split["kept_share_of_draws"] == pytest.approx(1.0)
    assert "not multiplied by consistency_coef=20.0" in r["loss"]
    for split in r["splits"].values():
        top = split["hessian_top_eigenvalues"]
        assert top[0] >= top[1] and split["lambda_max"] == top[0] > 0
        assert len(split["per_batch_lambda_max"]) == min(8, split["batches"])
        # the open-loop errors (k = 1..16), on at most 1,024 windows spread over the split's episodes
        loop = split["open_loop"]
        assert len(loop["latent"]) == len(loop["reward"]) == 16 and 0 < loop["windows"] <= 1024
        assert all(e > 0 for e in loop["latent"])
        # R1 of the split's loss at radius 0 and at the radii asked for (not the run's own 2.5e-5)
        assert set(split["r1"]) == {"0", "0.05"} and split["r1"]["0.05"] >= split["r1"]["0"] > 0
    # the common dataset: collected once, stated behaviour and seed, the same for every run
    data = torch.load(common / "dmc-cartpole-swingup.pt", weights_only=False)
    assert data["seed"] == 0 and data["behaviour"].startswith("uniform random") and len(data["episodes"]) == 2
    assert r["splits"]["common"]["windows"] == 2 * 498 and r["splits"]["common"]["dataset"].endswith(".pt")

    # Theorem 1's terms on the evaluated policy's own transitions: recompute them from the same
    # seeded greedy episode, independently of the agent's dynamics_loss
    th = r["theorem1"]
    assert th["name"] == "the bound's computable part (Omega omitted)" and th["n"] == 500
    assert set(th["r1"]) == {"2.5e-05", "0.05"} and th["r1_at_training_radius"] == th["r1"]["2.5e-05"]
    assert th["r1"]["0.05"] >= th["r1"]["2.5e-05"] > 0
    state = checkpoint.load(run_dir / "checkpoint.pt")
    cfg = from_dict(TDMPC2Config, {**state["config"], "device": "cpu", "seed": 0})
    env, agent, _ = setup(cfg)
    agent.load_state_dict(state["agent"])
    agent.model.eval()
    set_seed(0)
    episodes: list = []
    summary, values = evaluate(agent, env, 1, agent.discount, record=episodes)
    env.close()
    ep = episodes[0]
    with torch.no_grad():
        z = agent.model.encode(ep["obs"][:-1])
        errors = ((agent.model.next(z, ep["action"][1:]) - agent.model.encode(ep["obs"][1:])) ** 2).mean(-1)
    assert th["l_hat"] == pytest.approx(float(errors.mean()), rel=1e-5)
    assert th["m_loss"] == pytest.approx(float(errors.max()), rel=1e-5)
    assert th["value_error"]["mean_abs_error"] == pytest.approx(summary["value_abs_error"])
    assert th["value_error"]["per_episode"][0]["v_mc"] == pytest.approx(values[0]["v_mc"])

    no_buffer = train(build(TDMPC2Config, {**TINY, "save_buffer": False, "run_dir": str(tmp_path / "sweep" / "b")}))
    assert find_runs(tmp_path / "sweep") == [run_dir, no_buffer]
    with pytest.raises(ValueError, match="save_buffer=false"):
        diagnose_run(no_buffer)
    with pytest.raises(ValueError, match="splits must be some of"):
        diagnose_run(run_dir, splits=("replay",))
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "flatwm",
            "diagnose",
            str(run_dir),
            "--splits",
            "train,common",
            "--k",
            "1",
            "--max-iter",
            "5",
            "--spread-batches",
            "1",
            "--theorem-episodes",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0 and "lambda_max[common]" in out.stdout, out.stderr
    assert "wrote diagnostics.json in 1 run directory" in out.stdout
    # auto: the common datasets sit beside the runs, in PATH/common
    assert (run_dir / "common" / "dmc-cartpole-swingup.pt").exists()
