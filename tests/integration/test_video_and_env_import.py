"""Evaluation videos (``save_video=true``, ``flatwm eval video=``) and ``env.import=`` for
third-party Gymnasium environments."""

from __future__ import annotations

import csv
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("dm_control")
cv2 = pytest.importorskip("cv2")

from tiny import TINY_TDMPC2, episodes_cut_at  # noqa: E402

from flatwm.agents.tdmpc2 import TDMPC2Config  # noqa: E402
from flatwm.cli import main  # noqa: E402
from flatwm.config import build, parse_overrides  # noqa: E402
from flatwm.envs import make  # noqa: E402
from flatwm.train.run import train  # noqa: E402


def read_video(path: Path) -> tuple[list[np.ndarray], float]:
    capture = cv2.VideoCapture(str(path))
    frames = []
    ok, frame = capture.read()
    while ok:
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        ok, frame = capture.read()
    fps = capture.get(cv2.CAP_PROP_FPS)
    capture.release()
    return frames, fps


def test_training_with_save_video_writes_the_first_episode_of_each_evaluation_frame_by_frame(tmp_path: Path) -> None:
    # one evaluation (step 0; the run ends at step 1, before the next episode boundary) of two
    # episodes, cut at 100 steps: each video is 101 software-rendered frames, the bulk of this
    # test's time. Training itself: test_tdmpc2_training.py
    episode = 100
    cfg = build(
        TDMPC2Config,
        {
            **TINY_TDMPC2,
            "task": "dmc/cartpole-swingup",
            "mpc": False,
            "seed_steps": episode,  # seeding outlasts the run: no update
            "steps": 1,
            "eval_freq": episode,
            "eval_episodes": 2,
            "checkpoint_freq": 0,
            "threads": 1,
            "save_video": True,
            "run_dir": str(tmp_path / "run"),
        },
    )
    with episodes_cut_at("dmc", episode):
        run_dir = train(cfg)
        env = make(cfg.task, cfg.seed)
    with (run_dir / "eval.csv").open() as f:
        evals = list(csv.DictReader(f))
    videos = sorted(p.name for p in (run_dir / "videos").iterdir())
    assert videos == [f"step_{r['step']}.mp4" for r in evals] == ["step_0.mp4"]  # one per evaluation
    frames, fps = read_video(run_dir / "videos" / "step_0.mp4")
    # only the first of the two episodes: the reset frame, then one per decision
    assert len(frames) == env.max_episode_steps + 1 == float(evals[0]["episode_length"]) + 1 == episode + 1
    assert frames[0].shape == (240, 320, 3) and fps == pytest.approx(50.0)  # 2 x 0.01 s per decision
    env.reset()
    first = env.render().astype(float)  # the run's environment, made with the same seed, reset first
    assert np.abs(frames[0].astype(float) - first).mean() < 8.0  # equal up to MPEG-4 compression
    assert np.abs(frames[-1].astype(float) - frames[0]).mean() > 0.5  # the cart moved
    assert not list((run_dir / "videos").glob("*.partial.mp4"))
    env.close()


def test_atari_and_humanoidbench_frames() -> None:
    pytest.importorskip("ale_py")
    atari = make("atari/Pong", 0)
    atari.reset()
    frame = atari.render()
    assert frame.shape == (210, 160, 3) and frame.dtype == np.uint8 and atari.render_fps == 15.0
    assert atari.render(64, 48).shape == (48, 64, 3)
    atari.close()
    humanoid = make("humanoidbench/h1-walk", 0)
    humanoid.reset()
    assert humanoid.render().shape == (240, 320, 3) and humanoid.render_fps == pytest.approx(50.0)
    humanoid.close()


def test_save_video_is_refused_before_anything_is_written_where_nothing_renders(tmp_path: Path) -> None:
    cfg = build(
        TDMPC2Config, {**TINY_TDMPC2, "task": "gym/Pendulum-v1", "save_video": True, "run_dir": str(tmp_path / "r")}
    )
    with pytest.raises(ValueError, match="gym/Pendulum-v1 has no renderer"):
        train(cfg)
    assert not (tmp_path / "r").exists()


def test_env_import_registers_a_third_party_gymnasium_environment(tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    module, env_id = f"flatwm_test_envs_{uuid.uuid4().hex[:8]}", f"FlatwmTestPendulum{uuid.uuid4().hex[:8]}-v0"
    (tmp_path / f"{module}.py").write_text(
        "import gymnasium\n"
        f"gymnasium.register(id={env_id!r}, entry_point='gymnasium.envs.classic_control.pendulum:PendulumEnv', "
        "max_episode_steps=50)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ValueError, match=f"unknown task 'gym/{env_id}'"):
        make(f"gym/{env_id}", 0)  # not registered until its module is imported
    assert module not in sys.modules
    values = parse_overrides([f"task=gym/{env_id}", f"env.import={module}"])
    assert values["env_import"] == module  # env.import= is stored under env_import
    cfg = build(TDMPC2Config, {**TINY_TDMPC2, **values})
    env = make(cfg.task, cfg.seed, cfg.env_import)
    assert (env.obs_dim, env.action_dim, env.max_episode_steps) == (3, 1, 50)
    env.close()
    assert main(["describe", f"task=gym/{env_id}", f"env.import={module}", "model_size=1"]) == 0


def test_env_import_of_a_missing_module_names_it() -> None:
    with pytest.raises(ImportError, match="env.import='no_such_env_pkg_xyz'.*cannot import 'no_such_env_pkg_xyz'"):
        make("gym/Pendulum-v1", 0, "no_such_env_pkg_xyz")
    assert main(["describe", "task=gym/Pendulum-v1", "env.import=no_such_env_pkg_xyz"]) == 2
