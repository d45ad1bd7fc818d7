"""Any Gymnasium environment with a continuous (Box) action space, actions rescaled to [-1, 1]."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from torch import Tensor

DEFAULT_EPISODE_STEPS = 1000


def task_names() -> list[str]:
    return sorted(gymnasium.envs.registry.keys())


class GymEnv:
    episodic = True

    def __init__(self, env_id: str, seed: int) -> None:
        self._env = gymnasium.make(env_id)
        space = self._env.action_space
        if not isinstance(space, gymnasium.spaces.Box):
            self._env.close()
            raise ValueError(
                f"gym/{env_id} has a {type(space).__name__} action space; flatwm's continuous agents need a Box"
            )
        self.name = f"gym/{env_id}"
        self._low, self._high = space.low.astype(np.float64), space.high.astype(np.float64)
        if not (np.all(np.isfinite(self._low)) and np.all(np.isfinite(self._high))):
            raise ValueError(f"gym/{env_id} has an unbounded action space; actions must be rescalable to [-1, 1]")
        self.obs_dim = int(np.prod(self._env.observation_space.shape))
        self.action_dim = int(np.prod(space.shape))
        self.max_episode_steps = int(self._env.spec.max_episode_steps or DEFAULT_EPISODE_STEPS)
        self._seed: int | None = seed
        self._t = 0

    def reset(self) -> Tensor:
        self._t = 0
        obs, _ = self._env.reset(seed=self._seed)
        self._seed = None  # seed once; later resets continue the environment's own generator
        return torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(-1))

    def step(self, action: Tensor) -> tuple[Tensor, float, bool, dict[str, float]]:
        a = np.asarray(action, dtype=np.float64).reshape(self._low.shape)
        a = self._low + (np.clip(a, -1, 1) + 1) * 0.5 * (self._high - self._low)
        obs, reward, terminated, truncated, info = self._env.step(a.astype(self._env.action_space.dtype))
        self._t += 1
        done = bool(terminated or truncated or self._t >= self.max_episode_steps)
        extra = {"terminated": float(terminated), "success": float(info.get("success", info.get("is_success", 0.0)))}
        return torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(-1)), float(reward), done, extra

    def rng_state(self) -> Any:
        return self._env.unwrapped.np_random.bit_generator.state

    def set_rng_state(self, state: Any) -> None:
        self._seed = None
        self._env.unwrapped.np_random.bit_generator.state = state

    def close(self) -> None:
        self._env.close()


def make(name: str, seed: int) -> GymEnv:
    return GymEnv(name, seed)
