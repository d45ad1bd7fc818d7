"""Slow checks (``make test-slow``): TD-MPC2 + SAM learns cartpole-swingup; compile=true runs."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

pytest.importorskip("dm_control")

from flatwm.agents.tdmpc2 import TDMPC2Agent, TDMPC2Config  # noqa: E402
from flatwm.config import build  # noqa: E402
from flatwm.train.run import train  # noqa: E402

pytestmark = pytest.mark.slow


def test_tdmpc2_with_sam_learns_cartpole_swingup(tmp_path: Path) -> None:
    """The demo's run as it was before it was cut to 1500 steps (model size 1, sam.rho=2.5e-5,
    1000 seed steps, 2500 steps, ~15-20 min on 2 cores). Measured once (seed 1, one eval episode): 48.6 before learning, 164.6 at step 1500,
    190.3 at step 2500. The thresholds: below 150 before learning, above 150 and at least twice
    the untrained return at the end."""
    cfg = build(
        TDMPC2Config,
        {
            "task": "dmc/cartpole-swingup",
            "model_size": 1,
            "sam.rho": 2.5e-5,
            "seed_steps": 1000,
            "steps": 2500,
            "eval_freq": 1250,
            "eval_episodes": 2,
            "checkpoint_freq": 0,
            "progress": False,
            "run_dir": str(tmp_path / "run"),
        },
    )
    run_dir = train(cfg)
    with (run_dir / "eval.csv").open(newline="") as f:
        returns = [float(r["episode_reward"]) for r in csv.DictReader(f)]
    assert returns[0] < 150, returns
    assert returns[-1] > 150 and returns[-1] > 2 * returns[0], returns


def test_compiled_update_matches_eager() -> None:
    overrides = {"task": "dmc/cartpole-swingup", "model_size": 1, "batch_size": 32, "sam.rho": 1e-3}
    agents = []
    for compiled in (False, True):
        torch.manual_seed(0)
        agents.append(
            TDMPC2Agent(build(TDMPC2Config, {**overrides, "compile": compiled}), 5, 1, 500, False, torch.device("cpu"))
        )
    g = torch.Generator().manual_seed(0)
    batch = {
        "obs": torch.randn(4, 32, 5, generator=g),
        "action": torch.rand(3, 32, 1, generator=g) * 2 - 1,
        "reward": torch.rand(3, 32, 1, generator=g),
        "terminated": torch.zeros(3, 32, 1),
    }
    infos = []
    for agent in agents:
        torch.manual_seed(1)
        infos.append(agent.update(batch))
    assert infos[0]["consistency_loss"] == pytest.approx(infos[1]["consistency_loss"], rel=1e-4)
    assert infos[0]["sam/perturbation_norm"] == pytest.approx(infos[1]["sam/perturbation_norm"], rel=1e-4)
    for a, b in zip(agents[0].model.state_dict().values(), agents[1].model.state_dict().values()):
        assert torch.allclose(a, b, atol=1e-4)
