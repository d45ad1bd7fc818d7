"""Replay of whole episodes, sampled as windows of consecutive steps.

An episode of T transitions is stored as T + 1 entries: the reset observation (with NaN action
and reward) and then each (observation, action that led to it, reward, terminated). A sample is
``batch_size`` windows of ``horizon + 1`` consecutive entries from one episode each, drawn
uniformly over all such windows; it is returned time-major as TD-MPC2 trains on it.
When the stored entries exceed ``capacity``, the oldest episodes are dropped whole.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
import torch
from torch import Tensor

KEYS = ("obs", "action", "reward", "terminated")


class EpisodeBuffer:
    def __init__(self, capacity: int, horizon: int, batch_size: int) -> None:
        if capacity < horizon + 1:
            raise ValueError(f"buffer capacity {capacity} is smaller than one window of horizon + 1 = {horizon + 1}")
        self.capacity, self.horizon, self.batch_size = capacity, horizon, batch_size
        self._episodes: deque[dict[str, Tensor]] = deque()
        self._entries = 0
        self.num_episodes = 0  # ever added

    def __len__(self) -> int:
        """Entries stored now."""
        return self._entries

    @property
    def transitions(self) -> int:
        """Transitions stored now (each stored episode's entries less its reset entry)."""
        return self._entries - len(self._episodes)

    def add(self, episode: dict[str, Tensor]) -> None:
        missing = [k for k in KEYS if k not in episode]
        if missing:
            raise KeyError(f"an episode needs the keys {list(KEYS)}; missing {missing}")
        length = episode["obs"].shape[0]
        if any(episode[k].shape[0] != length for k in KEYS):
            raise ValueError(f"episode fields differ in length: { {k: episode[k].shape[0] for k in KEYS} }")
        if length < self.horizon + 1:
            raise ValueError(f"an episode of {length} entries is shorter than one window ({self.horizon + 1})")
        self._episodes.append({k: episode[k].detach().cpu() for k in KEYS})
        self._entries += length
        self.num_episodes += 1
        while self._entries > self.capacity and len(self._episodes) > 1:
            self._entries -= self._episodes.popleft()["obs"].shape[0]

    def sample(self, generator: np.random.Generator) -> dict[str, Tensor]:
        """``obs`` (H+1, B, O); ``action`` (H, B, A), ``reward`` and ``terminated`` (H, B, 1)."""
        if not self._episodes:
            raise RuntimeError("cannot sample from an empty replay buffer")
        windows = np.array([ep["obs"].shape[0] - self.horizon for ep in self._episodes])
        ends = np.cumsum(windows)
        flat = generator.integers(0, ends[-1], size=self.batch_size)
        which = np.searchsorted(ends, flat, side="right")
        starts = flat - (ends[which] - windows[which])
        span = self.horizon + 1
        out = {k: torch.stack([self._episodes[e][k][s : s + span] for e, s in zip(which, starts)], 1) for k in KEYS}
        return {
            "obs": out["obs"],
            "action": out["action"][1:],
            "reward": out["reward"][1:].unsqueeze(-1),
            "terminated": out["terminated"][1:].unsqueeze(-1),
        }

    def state_dict(self) -> dict[str, Any]:
        return {"episodes": list(self._episodes), "num_episodes": self.num_episodes, "capacity": self.capacity}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._episodes = deque(state["episodes"])
        self._entries = sum(ep["obs"].shape[0] for ep in self._episodes)
        self.num_episodes = int(state["num_episodes"])
