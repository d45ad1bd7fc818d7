"""Replay of the step stream, sampled as windows of consecutive steps (TWISTER, DreamerV3).

Every environment step is appended as it happens: the observation, the one-hot action that led
to it (zeros at an episode's first step), the reward, whether the episode terminated there, and
whether it is an episode's first step. A window is any ``length`` consecutive entries of the
stream, across episode boundaries (``is_first`` tells the model where they are); windows are
drawn uniformly among those fully observed. The stream is a ring of ``capacity`` steps, so the
oldest steps go first. Samples are batch-major: ``(B, L, ...)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor


class StreamBuffer:
    def __init__(self, capacity: int, length: int, obs_shape: tuple[int, ...], num_actions: int) -> None:
        if capacity < length:
            raise ValueError(f"buffer capacity {capacity} is smaller than one window of {length} steps")
        self.capacity, self.length = capacity, length
        self.obs_shape, self.num_actions = tuple(obs_shape), num_actions
        # allocated on first use: untouched pages cost nothing, a 100k-step Atari run uses ~1.2 GB
        self._data: dict[str, Tensor] | None = None
        self.total = 0  # steps ever appended

    def _allocate(self) -> dict[str, Tensor]:
        n = self.capacity
        return {
            "obs": torch.empty(n, *self.obs_shape, dtype=torch.uint8),
            "action": torch.empty(n, self.num_actions),
            "reward": torch.empty(n),
            "terminated": torch.empty(n),
            "is_first": torch.empty(n),
        }

    @property
    def windows(self) -> int:
        """Windows that can be sampled now."""
        return max(0, min(self.total, self.capacity) - self.length + 1)

    def add(self, obs: Tensor, action: Tensor, reward: float, terminated: float, is_first: bool) -> None:
        if tuple(obs.shape) != self.obs_shape:
            raise ValueError(f"observation of shape {tuple(obs.shape)}, the buffer holds {self.obs_shape}")
        if self._data is None:
            self._data = self._allocate()
        i = self.total % self.capacity
        self._data["obs"][i] = obs
        self._data["action"][i] = action
        self._data["reward"][i] = reward
        self._data["terminated"][i] = terminated
        self._data["is_first"][i] = float(is_first)
        self.total += 1

    def sample(self, generator: np.random.Generator, batch_size: int) -> dict[str, Tensor]:
        """``obs`` (B, L, C, H, W) uint8, ``action`` (B, L, A), ``reward``, ``cont`` (1 - terminated)
        and ``is_first`` (B, L)."""
        if self.windows == 0 or self._data is None:
            raise RuntimeError(f"the replay holds {self.total} steps, fewer than one window of {self.length}")
        oldest = max(0, self.total - self.capacity)
        starts = oldest + generator.integers(0, self.windows, size=batch_size)
        index = torch.from_numpy((starts[:, None] + np.arange(self.length)[None]) % self.capacity)
        d = self._data
        return {
            "obs": d["obs"][index],
            "action": d["action"][index],
            "reward": d["reward"][index],
            "cont": 1.0 - d["terminated"][index],
            "is_first": d["is_first"][index],
        }

    def state_dict(self) -> dict[str, Any]:
        n = min(self.total, self.capacity)
        data = {} if self._data is None else {k: v[:n].clone() for k, v in self._data.items()}
        return {"total": self.total, "capacity": self.capacity, "data": data}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(f"a replay of capacity {state['capacity']} cannot load into one of {self.capacity}")
        self.total = int(state["total"])
        self._data = None
        if state["data"]:
            self._data = self._allocate()
            n = state["data"]["obs"].shape[0]
            for k, v in state["data"].items():
                self._data[k][:n] = v
