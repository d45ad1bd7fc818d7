"""Atari-100k games as TWISTER (and DreamerV3) play them, on ale-py (ROMs bundled since 0.9).

The preprocessing is gym's ``AtariPreprocessing`` as TWISTER configures it, written here because
TWISTER's gym 0.19 / atari-py stack no longer installs: each decision repeats the action for 4
frames and sums their rewards (unclipped), the observation is the pixel-wise max of the last two
frames, resized to 64x64 RGB with area interpolation; sticky actions off; the minimal action set;
a reset is followed by 1-30 no-ops; losing a life does not end the episode; an episode is cut at
108,000 frames (27,000 decisions, a truncation, not a termination).

Observations are ``uint8`` tensors of shape ``(3, 64, 64)``. Actions are one-hot (or any score)
vectors of length ``action_dim`` (the argmax is taken) or integer indices.
"""

from __future__ import annotations

import pickle
from typing import Any

import cv2
import numpy as np
import torch
from ale_py.env import AtariEnv as _ALE
from torch import Tensor

from flatwm.envs.atari_scores import human_normalised, scores

FRAME_SKIP = 4
IMAGE_SIZE = 64
NOOP_MAX = 30
MAX_FRAMES = 108_000


class AtariEnv:
    episodic = True
    discrete = True

    def __init__(
        self,
        game: str,
        seed: int,
        frame_skip: int = FRAME_SKIP,
        image_size: int = IMAGE_SIZE,
        noop_max: int = NOOP_MAX,
        max_frames: int = MAX_FRAMES,
    ) -> None:
        if game not in scores():
            raise ValueError(f"unknown Atari-100k game {game!r}; games: {', '.join(task_names())}")
        self.game, self.name = game, f"atari/{game}"
        self.frame_skip, self.image_size, self.noop_max = frame_skip, image_size, noop_max
        self._ale = _ALE(
            game=scores()[game].rom,
            obs_type="rgb",
            frameskip=1,
            repeat_action_probability=0.0,
            full_action_space=False,
        )
        self.action_dim = int(self._ale.action_space.n)
        self.obs_shape = (3, image_size, image_size)
        self.obs_dim = int(np.prod(self.obs_shape))
        self.max_episode_steps = max_frames // frame_skip
        self.render_fps = 60.0 / frame_skip  # the emulator runs at 60 frames per second
        self._rng = np.random.default_rng(seed)
        self._ale.reset(seed=int(self._rng.integers(2**31)))
        self._needs_reset = True
        self._t = 0
        h, w, _ = self._ale.observation_space.shape
        self._frames = np.zeros((2, h, w, 3), dtype=np.uint8)

    def _screen(self, into: np.ndarray) -> None:
        self._ale.ale.getScreenRGB(into)

    def _obs(self) -> Tensor:
        frame = np.maximum(self._frames[0], self._frames[1])
        small = cv2.resize(frame, (self.image_size, self.image_size), interpolation=cv2.INTER_AREA)
        return torch.from_numpy(np.ascontiguousarray(small.transpose(2, 0, 1)))

    def reset(self) -> Tensor:
        ale = self._ale.ale
        ale.reset_game()
        noops = int(self._rng.integers(1, self.noop_max + 1)) if self.noop_max > 0 else 0
        for _ in range(noops):
            ale.act(0)
            if ale.game_over():
                ale.reset_game()
        self._screen(self._frames[0])
        self._frames[1].fill(0)
        self._t = 0
        self._needs_reset = False
        return self._obs()

    def step(self, action: Tensor | int) -> tuple[Tensor, float, bool, dict[str, float]]:
        if self._needs_reset:
            raise RuntimeError(f"{self.name}: step() after the episode ended; call reset() first")
        index = (
            int(action)
            if isinstance(action, int) or torch.as_tensor(action).dim() == 0
            else int(torch.as_tensor(action).argmax())
        )
        if not 0 <= index < self.action_dim:
            raise ValueError(f"{self.name} has actions 0..{self.action_dim - 1}, got {index}")
        ale, code = self._ale.ale, self._ale._action_set[index]
        reward, terminated = 0.0, False
        for k in range(self.frame_skip):
            reward += ale.act(code)
            terminated = ale.game_over()
            if terminated:
                break
            # gym's AtariPreprocessing keeps the last two frames of the skip for the max-pool
            if k == self.frame_skip - 2:
                self._screen(self._frames[1])
            elif k == self.frame_skip - 1:
                self._screen(self._frames[0])
        self._t += 1
        truncated = self._t >= self.max_episode_steps
        done = terminated or truncated
        self._needs_reset = done
        return self._obs(), float(reward), done, {"terminated": float(terminated), "success": 0.0}

    def render(self, width: int = 160, height: int = 210) -> np.ndarray:
        """The last emulator frame (the agent sees its max-pool with the one before), resized."""
        frame = self._frames[0]
        if frame.shape[:2] == (height, width):
            return frame.copy()
        return cv2.resize(frame, (width, height), interpolation=cv2.INTER_NEAREST)

    def human_normalised(self, score: float) -> float:
        return human_normalised(self.game, score)

    def sample_action(self, rng: np.random.Generator) -> Tensor:
        """A uniformly random action, one-hot."""
        return torch.nn.functional.one_hot(torch.tensor(int(rng.integers(self.action_dim))), self.action_dim).float()

    def rng_state(self) -> Any:
        return {
            "noop": self._rng.bit_generator.state,
            "ale": pickle.dumps(self._ale.ale.cloneState(include_rng=True)),
            "frames": self._frames.copy(),
            "t": self._t,
            "needs_reset": self._needs_reset,
        }

    def set_rng_state(self, state: Any) -> None:
        self._rng.bit_generator.state = state["noop"]
        self._ale.ale.restoreState(pickle.loads(state["ale"]))
        self._frames[:] = state["frames"]
        self._t, self._needs_reset = int(state["t"]), bool(state["needs_reset"])

    def close(self) -> None:
        self._ale.close()


def make(name: str, seed: int) -> AtariEnv:
    return AtariEnv(name, seed)


def task_names() -> list[str]:
    return sorted(scores())
