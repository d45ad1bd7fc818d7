"""TWISTER trained for real on ALE Pong at tiny sizes: SAM off and on, run files, a killed run
resumed to the same result, and the CLI. Pong's episodes are cut at 100 steps here
(tiny.episodes_cut_at): an evaluation is then a tenth of a random agent's full game."""

from __future__ import annotations

import json
import math
import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

pytest.importorskip("ale_py")

from tiny import assert_same_run, episodes_cut_at, rows, run_config  # noqa: E402

from flatwm.agents.twister import TwisterAgent, TwisterConfig, make_agent  # noqa: E402
from flatwm.envs.atari import AtariEnv  # noqa: E402
from flatwm.train import checkpoint  # noqa: E402
from flatwm.train.preempt import Preempted  # noqa: E402
from flatwm.train.run import train  # noqa: E402
from flatwm.train.stream import StreamTrainer  # noqa: E402

TINY = {
    "agent": "twister",
    "task": "atari/Pong",
    "preset": "tiny",
    "batch_size": 4,
    "seq_len": 16,
    "horizon": 5,
    "cnn": 4,
    "hidden": 64,
    "blocks": 1,
    "cpc_steps": 4,
    "prefill": 20,
    "steps": 48,
    "eval_freq": 48,
    "eval_episodes": 1,
    "checkpoint_freq": 0,
    "progress": False,
    "threads": 1,
}
# Pong's episodes (cut at 100 steps) outlast these runs: the prefill of 20 windows of 16 is the reset
# and 34 steps, the 34th trained on, so a run of `steps` trained steps ends at env_step steps + 33
PREFILL_STEPS = 20 + 16 - 3

# every network a resumed run must restore, compared bit for bit
TWISTER_PARTS = ("model", "actor", "critic", "slow_critic")


@pytest.fixture(scope="module", autouse=True)
def short_pong_episodes() -> Iterator[None]:
    with episodes_cut_at("atari", 100):
        yield


def config(run_dir: Path, **overrides: object) -> TwisterConfig:
    return run_config(TwisterConfig, TINY, run_dir, **overrides)


# checkpoints at step 32 (mid-episode) and at the end; the resume test cuts a run after the first
RESUMABLE = {"sam.rho": 0.0, "checkpoint_freq": 32}


@pytest.fixture(scope="module")
def sam_off_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One finished run with SAM off: the smoke test's first variant, the whole run the resume test
    compares against, and (a copy of it) the run diagnosed."""
    return train(config(tmp_path_factory.mktemp("twister") / "whole", **RESUMABLE))


@pytest.mark.parametrize("rho", [0.0, 1e-3])
def test_tiny_twister_trains_on_pong_with_sam_off_and_on(
    tmp_path: Path, rho: float, request: pytest.FixtureRequest
) -> None:
    run_dir = (
        request.getfixturevalue("sam_off_run") if rho == 0 else train(config(tmp_path / "run", **{"sam.rho": rho}))
    )
    for name in ("config.json", "meta.json", "eval.csv", "train.csv", "value_error.csv", checkpoint.CHECKPOINT):
        assert (run_dir / name).exists(), name
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["description"]["parameters"]["world_model"] > 0
    (ev,) = rows(run_dir / "eval.csv")
    assert ev["step"] == "48" and ev["env_step"] == str(48 + PREFILL_STEPS) and ev["updates"] == "48"
    assert -21 <= float(ev["episode_reward"]) <= 21
    assert float(ev["episode_hns"]) == pytest.approx((float(ev["episode_reward"]) + 20.7) / 35.3)
    last = rows(run_dir / "train.csv")[-1]
    for key in (
        "image_loss",
        "kl_dynamics_loss",
        "reward_loss",
        "cont_loss",
        "cpc_loss",
        "cpc_acc_0",
        "actor_loss",
        "critic_loss",
    ):
        assert math.isfinite(float(last[key])), key
    assert ("sam/sharpness" in last) == (rho > 0)
    (v,) = rows(run_dir / "value_error.csv")
    assert float(v["abs_error"]) == pytest.approx(abs(float(v["v_hat"]) - float(v["v_mc"])))


def test_a_run_of_short_episodes_makes_its_updates_evaluates_on_cadence_and_evicts_nothing(tmp_path: Path) -> None:
    # as the official schedule: `steps` updates after the prefill, an evaluation every `eval_freq`
    # of them, and a replay that keeps every step however many episode resets it also holds
    cfg = config(tmp_path, steps=32, prefill=2, eval_freq=16, eval_episodes=1)
    env = AtariEnv("Pong", cfg.seed, max_frames=8)  # episodes of 2 steps (time limit of 8 frames)
    torch.manual_seed(cfg.seed)
    agent = make_agent(cfg, env, torch.device("cpu"))
    trainer = StreamTrainer(cfg, env, agent, tmp_path, torch.device("cpu"))
    state = trainer.train()
    env.close()
    # 17 entries (2 windows of 16) at the 11th environment step, the first trained on
    assert agent.updates == 32 and state.step == 32 and state.env_step == 32 + 10
    buffer = trainer.buffer
    assert state.episode == 21 and buffer.total == state.env_step + state.episode  # every step, and a reset per episode
    assert buffer.total <= buffer.capacity  # nothing evicted (a ring of steps + seq_len + prefill would have)
    evals = [(r["step"], r["updates"]) for r in rows(tmp_path / "eval.csv")]
    assert evals == [("16", "16"), ("32", "32")]


@pytest.mark.parametrize("how", ["killed", "preempted"])
def test_killed_or_preempted_run_resumes_to_the_same_result(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, sam_off_run: Path, how: str
) -> None:
    settings = RESUMABLE
    whole = sam_off_run

    calls = {"n": 0}
    original = TwisterAgent.update

    def dies(self: TwisterAgent, batch: dict) -> dict:
        calls["n"] += 1
        if calls["n"] == 40:  # after the mid-episode checkpoint at step 32
            if how == "killed":
                raise KeyboardInterrupt("killed")
            os.kill(os.getpid(), signal.SIGTERM)  # the scheduler's warning: acted on after this step
        return original(self, batch)

    monkeypatch.setattr(TwisterAgent, "update", dies)
    with pytest.raises(KeyboardInterrupt if how == "killed" else Preempted):
        train(config(tmp_path / "cut", **settings))
    monkeypatch.setattr(TwisterAgent, "update", original)
    cut = tmp_path / "cut"
    saved = checkpoint.load(cut / checkpoint.CHECKPOINT)["loop"]["step"]
    if how == "killed":
        assert saved == 32  # the last periodic checkpoint
    else:  # checkpointed where it stopped, mid-episode (Pong's episodes outlast the run)
        record = json.loads((cut / "preempted.json").read_text())
        assert saved == record["step"] == 40 and record["mid_episode"] and record["signal"] == "SIGTERM"
    train(config(cut, resume=True, **settings))
    assert_same_run(cut, whole, TWISTER_PARTS)
    with pytest.raises(ValueError, match="differs from the checkpoint"):
        train(config(cut, resume=True, **{**settings, "model_lr": 1e-3}))


def test_preempted_during_the_last_evaluation_resumes_to_the_same_result(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, sam_off_run: Path
) -> None:
    """SIGTERM during the evaluation at the end: abandoned, nothing logged, checkpointed with it still
    due; the resumed run evaluates from the same random state and ends as the uninterrupted one."""
    calls = {"n": 0}
    original = TwisterAgent.act

    def signalled(self: TwisterAgent, obs: torch.Tensor, t0: bool, eval_mode: bool) -> torch.Tensor:
        calls["n"] += eval_mode
        if eval_mode and calls["n"] == 30:
            os.kill(os.getpid(), signal.SIGTERM)
        return original(self, obs, t0, eval_mode)

    monkeypatch.setattr(TwisterAgent, "act", signalled)
    with pytest.raises(Preempted):
        train(config(tmp_path / "cut", **RESUMABLE))
    monkeypatch.undo()
    cut = tmp_path / "cut"
    assert not (cut / "eval.csv").exists() or rows(cut / "eval.csv") == []
    assert not json.loads((cut / "preempted.json").read_text())["mid_episode"]
    train(config(cut, resume=True, **RESUMABLE))
    assert_same_run(cut, sam_off_run, TWISTER_PARTS)


def test_cli_describes_the_published_agent_and_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    # in this process: `python -m flatwm` itself is run as a subprocess by test_cli_and_example.py
    from flatwm import cli

    assert cli.main(["describe", "agent=twister", "task=atari/Pong"]) == 0
    counts = json.loads(capsys.readouterr().out)["parameters"]
    assert counts["world_model"] == 41_299_075 and counts["actor"] == 1_053_702 and counts["critic"] == 1_181_439
    bad = cli.main(["train", "agent=twister", "task=dmc/cartpole-swingup", "preset=tiny", f"run_dir={tmp_path / 'x'}"])
    assert bad != 0 and "atari/<Game>" in capsys.readouterr().err
    bad = cli.main(["train", "agent=twister", "preset=small"])
    assert bad != 0 and "preset must be one of" in capsys.readouterr().err


def test_diagnose_a_twister_run(tmp_path: Path, sam_off_run: Path) -> None:
    import shutil

    from flatwm.diagnostics.run import OUTPUT, diagnose_run

    run_dir = tmp_path / "run"  # a copy: the shared run stays as the other tests read it
    shutil.copytree(sam_off_run, run_dir)
    result = diagnose_run(run_dir, k=2, max_iter=15)
    assert (run_dir / OUTPUT).exists()
    split = result["splits"]["train"]
    top = split["hessian_top_eigenvalues"]
    # consecutive windows of seq_len 16 from the replay's steps, 4 to a batch: 5 windows, 2 batches
    windows = (48 + PREFILL_STEPS + 1) // 16
    assert (
        len(top) == 2
        and top[0] >= top[1]
        and len(split["per_batch_lambda_max"]) == split["batches"] == -(-windows // 4)
    )
    # the entries in the replay (the prefill's steps, the trained steps, the reset), the mean KL on them
    assert split["steps"] == 48 + PREFILL_STEPS + 1 and split["loss"] > 0
    assert "TD-MPC2 runs, not twister" in result["theorem1_not_computed"]
