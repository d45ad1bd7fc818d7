"""The Atari-100k wrapper on real ALE games: frames, max-pooling, no-op starts, the frame cap,
unclipped rewards, determinism and emulator snapshots."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

pytest.importorskip("ale_py")

from flatwm.envs import make, task_names  # noqa: E402
from flatwm.envs.atari import AtariEnv, human_normalised, scores  # noqa: E402


def test_the_26_games_and_their_scores() -> None:
    names = task_names("atari")
    assert len(names) == 26 and "atari/Pong" in names and "atari/MsPacman" in names
    assert human_normalised("Pong", scores()["Pong"].human) == pytest.approx(1.0)
    assert human_normalised("Breakout", 1.7) == pytest.approx(0.0)
    with pytest.raises(ValueError, match="did you mean atari/Pong"):
        make("atari/Pongg", 0)


def test_frames_actions_and_no_op_starts() -> None:
    env = make("atari/Pong", 0)
    obs = env.reset()
    assert obs.shape == (3, 64, 64) and obs.dtype == torch.uint8
    assert env.action_dim == 6 and env.max_episode_steps == 27_000  # minimal action set; 108k frames
    frames = []
    for _ in range(6):
        env.reset()
        frames.append(env._ale.ale.getEpisodeFrameNumber())
    assert all(1 <= f <= 30 for f in frames) and len(set(frames)) > 1  # 1..30 random no-ops
    with pytest.raises(ValueError, match="actions 0..5"):
        env.step(7)
    env.close()


def test_an_observation_is_the_max_of_the_last_two_frames_resized() -> None:
    env = AtariEnv("Breakout", seed=1)
    env.reset()
    for _ in range(20):
        env.step(1)
    snap = env._ale.ale.cloneState(include_rng=True)
    obs, *_ = env.step(torch.tensor([0.0, 0.0, 1.0, 0.0]))  # one-hot: action 2
    env._ale.ale.restoreState(snap)
    ale, screens = env._ale.ale, []
    for _ in range(4):
        ale.act(env._ale._action_set[2])
        screens.append(ale.getScreenRGB())
    pooled = np.maximum(screens[2], screens[3])
    expected = cv2.resize(pooled, (64, 64), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
    assert np.array_equal(obs.numpy(), expected)


def test_rewards_are_unclipped_and_life_loss_does_not_end_the_episode() -> None:
    env = AtariEnv("MsPacman", seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    rewards, lives, done = [], [], False
    while not done and len(rewards) < 3000:
        _, r, done, info = env.step(int(rng.integers(env.action_dim)))
        rewards.append(r)
        lives.append(env._ale.ale.lives())
    assert max(rewards) >= 10  # a pellet is worth 10 points
    assert len(set(lives)) > 1  # lives were lost along the way, and the episode went on
    env.close()


def test_the_frame_cap_truncates_and_steps_are_deterministic() -> None:
    env = AtariEnv("Pong", seed=3, max_frames=40)
    env.reset()
    out = [env.step(0) for _ in range(10)]
    assert [o[2] for o in out] == [False] * 9 + [True]
    assert out[-1][3]["terminated"] == 0.0  # a truncation
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)

    def play(seed: int) -> list[bytes]:
        e = AtariEnv("Breakout", seed=seed)
        e.reset()
        return [e.step(i % 4)[0].numpy().tobytes() for i in range(40)]

    assert play(5) == play(5)


def test_rng_state_round_trips_mid_episode() -> None:
    env = AtariEnv("Breakout", seed=2)
    env.reset()
    for i in range(30):
        env.step(i % 4)
    state = env.rng_state()
    first = [env.step(i % 4)[0] for i in range(30)]
    env.set_rng_state(state)
    again = [env.step(i % 4)[0] for i in range(30)]
    assert all(torch.equal(a, b) for a, b in zip(first, again))
