"""Replay of whole episodes, sampled as the official TD-MPC2 samples it (torchrl's SliceSampler).

An episode of T transitions is stored as T + 1 entries: the reset observation (with NaN action
and reward) and then each (observation, action that led to it, reward, terminated). A sample is
``batch_size`` windows of ``horizon + 1`` consecutive entries, each from an episode drawn
uniformly among the stored episodes at least one window long, starting uniformly within it:
a short episode is drawn as often as a long one. It is returned time-major as TD-MPC2 trains on
it. Episodes come in whole, once they end: the one being collected is never drawn.
The buffer holds the newest ``capacity`` entries, as the official ring of steps does: the oldest
episode loses its first entries, and its tail is drawn as an episode of its own while it is a
window long. Episodes shorter than a window take capacity but are never drawn.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

KEYS = ("obs", "action", "reward", "terminated")


def stack_windows(windows: Sequence[tuple[dict[str, Tensor], int]], span: int) -> dict[str, Tensor]:
    """Windows of ``span`` entries, each (episode, start), as the time-major batch an update takes:
    ``obs`` (span, B, O); ``action`` (span - 1, B, A), ``reward`` and ``terminated`` (span - 1, B, 1),
    an entry's action and reward being those that led to it (the first entry's are dropped)."""
    out = {k: torch.stack([ep[k][s : s + span] for ep, s in windows], 1) for k in KEYS}
    return {
        "obs": out["obs"],
        "action": out["action"][1:],
        "reward": out["reward"][1:].unsqueeze(-1),
        "terminated": out["terminated"][1:].unsqueeze(-1),
    }


class EpisodeBuffer:
    def __init__(self, capacity: int, horizon: int, batch_size: int) -> None:
        if capacity < horizon + 1:
            raise ValueError(f"buffer capacity {capacity} is smaller than one window of horizon + 1 = {horizon + 1}")
        self.capacity, self.horizon, self.batch_size = capacity, horizon, batch_size
        self._episodes: deque[dict[str, Tensor]] = deque()
        self._entries = 0
        self._head_cut = False  # whether the oldest episode has lost its first entries (its reset among them)
        self.num_episodes = 0  # ever added

    def __len__(self) -> int:
        """Entries stored now."""
        return self._entries

    @property
    def transitions(self) -> int:
        """Transitions stored now (the entries less the reset entries still stored)."""
        return self._entries - len(self._episodes) + int(self._head_cut)

    def add(self, episode: dict[str, Tensor]) -> None:
        missing = [k for k in KEYS if k not in episode]
        if missing:
            raise KeyError(f"an episode needs the keys {list(KEYS)}; missing {missing}")
        length = episode["obs"].shape[0]
        if any(episode[k].shape[0] != length for k in KEYS):
            raise ValueError(f"episode fields differ in length: { {k: episode[k].shape[0] for k in KEYS} }")
        if length < 1:
            raise ValueError("an episode needs at least its reset entry, got 0 entries")
        self._episodes.append({k: episode[k].detach().cpu() for k in KEYS})
        self._entries += length
        self.num_episodes += 1
        excess = self._entries - self.capacity
        while excess > 0:  # overwrite the oldest entries
            oldest = self._episodes[0]
            cut = min(excess, oldest["obs"].shape[0])
            if cut == oldest["obs"].shape[0]:
                self._episodes.popleft()
                self._head_cut = False
            else:  # a copy, so the dropped entries are freed
                self._episodes[0] = {k: v[cut:].clone() for k, v in oldest.items()}
                self._head_cut = True
            self._entries -= cut
            excess -= cut

    def sample(self, generator: np.random.Generator) -> dict[str, Tensor]:
        """``obs`` (H+1, B, O); ``action`` (H, B, A), ``reward`` and ``terminated`` (H, B, 1)."""
        if not self._episodes:
            raise RuntimeError("cannot sample from an empty replay buffer")
        span = self.horizon + 1
        lengths = np.array([ep["obs"].shape[0] for ep in self._episodes])
        drawable = np.flatnonzero(lengths >= span)
        if not drawable.size:
            raise RuntimeError(
                f"no stored episode is one window (horizon + 1 = {span} entries) long; the longest has {lengths.max()}"
            )
        which = drawable[generator.integers(0, drawable.size, size=self.batch_size)]
        starts = generator.integers(0, lengths[which] - span + 1)
        return stack_windows([(self._episodes[e], s) for e, s in zip(which, starts)], span)

    def state_dict(self) -> dict[str, Any]:
        return {
            "episodes": list(self._episodes),
            "num_episodes": self.num_episodes,
            "capacity": self.capacity,
            "head_cut": self._head_cut,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._episodes = deque(state["episodes"])
        self._entries = sum(ep["obs"].shape[0] for ep in self._episodes)
        self.num_episodes = int(state["num_episodes"])
        self._head_cut = bool(state.get("head_cut", False))  # checkpoints before the ring kept whole episodes
