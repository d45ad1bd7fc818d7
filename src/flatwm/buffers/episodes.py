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
    return _as_batch({k: torch.stack([ep[k][s : s + span] for ep, s in windows], 1) for k in KEYS})


def _as_batch(entries: dict[str, Tensor]) -> dict[str, Tensor]:
    """Time-major entries (span, B, ...) per key as the batch an update takes (stack_windows)."""
    return {
        "obs": entries["obs"],
        "action": entries["action"][1:],
        "reward": entries["reward"][1:].unsqueeze(-1),
        "terminated": entries["terminated"][1:].unsqueeze(-1),
    }


class EpisodeBuffer:
    def __init__(self, capacity: int, horizon: int, batch_size: int) -> None:
        if capacity < horizon + 1:
            raise ValueError(f"buffer capacity {capacity} is smaller than one window of horizon + 1 = {horizon + 1}")
        self.capacity, self.horizon, self.batch_size = capacity, horizon, batch_size
        # The entries live in one ring per key, allocated at the first episode (its shapes and
        # dtypes), each episode a (ring position of its first entry, length) span: a batch is then
        # one index_select per key, where a slice and a stack per window took 4-7 ms an update.
        self._ring: dict[str, Tensor] = {}
        self._spans: deque[tuple[int, int]] = deque()
        self._write = 0  # the ring position of the next entry
        self._entries = 0
        self._head_cut = False  # whether the oldest episode has lost its first entries (its reset among them)
        self.num_episodes = 0  # ever added

    def __len__(self) -> int:
        """Entries stored now."""
        return self._entries

    @property
    def transitions(self) -> int:
        """Transitions stored now (the entries less the reset entries still stored)."""
        return self._entries - len(self._spans) + int(self._head_cut)

    def add(self, episode: dict[str, Tensor]) -> None:
        missing = [k for k in KEYS if k not in episode]
        if missing:
            raise KeyError(f"an episode needs the keys {list(KEYS)}; missing {missing}")
        length = episode["obs"].shape[0]
        if any(episode[k].shape[0] != length for k in KEYS):
            raise ValueError(f"episode fields differ in length: { {k: episode[k].shape[0] for k in KEYS} }")
        if length < 1:
            raise ValueError("an episode needs at least its reset entry, got 0 entries")
        if self._ring:
            wrong = {
                k: (tuple(episode[k].shape[1:]), episode[k].dtype)
                for k in KEYS
                if (episode[k].shape[1:], episode[k].dtype) != (self._ring[k].shape[1:], self._ring[k].dtype)
            }
            if wrong:
                stored = {k: (tuple(self._ring[k].shape[1:]), self._ring[k].dtype) for k in wrong}
                raise ValueError(f"episode fields' (shape, dtype) per entry {wrong} differ from the stored {stored}")
        else:
            self._ring = {k: torch.empty((self.capacity, *episode[k].shape[1:]), dtype=episode[k].dtype) for k in KEYS}
        kept = min(length, self.capacity)  # of an episode longer than the ring only its newest entries remain
        where = self._positions(self._write, kept)
        for k in KEYS:
            self._ring[k].index_copy_(0, where, episode[k].detach().cpu()[length - kept :])
        # an episode's entry j sits at ring position (first + j) % capacity; entries of it never
        # written are the ones the cut below drops at once
        self._spans.append(((self._write - (length - kept)) % self.capacity, length))
        self._write = (self._write + kept) % self.capacity
        self._entries += length
        self.num_episodes += 1
        excess = self._entries - self.capacity
        while excess > 0:  # the oldest entries are overwritten
            start, size = self._spans[0]
            cut = min(excess, size)
            if cut == size:
                self._spans.popleft()
                self._head_cut = False
            else:
                self._spans[0] = ((start + cut) % self.capacity, size - cut)
                self._head_cut = True
            self._entries -= cut
            excess -= cut

    def _positions(self, start: int, count: int) -> Tensor:
        return (start + torch.arange(count)) % self.capacity

    def sample(self, generator: np.random.Generator) -> dict[str, Tensor]:
        """``obs`` (H+1, B, O); ``action`` (H, B, A), ``reward`` and ``terminated`` (H, B, 1)."""
        if not self._spans:
            raise RuntimeError("cannot sample from an empty replay buffer")
        span = self.horizon + 1
        firsts, lengths = (np.array(column) for column in zip(*self._spans))
        drawable = np.flatnonzero(lengths >= span)
        if not drawable.size:
            raise RuntimeError(
                f"no stored episode is one window (horizon + 1 = {span} entries) long; the longest has {lengths.max()}"
            )
        which = drawable[generator.integers(0, drawable.size, size=self.batch_size)]
        starts = generator.integers(0, lengths[which] - span + 1)
        # time-major ring positions: row t holds each window's entry t
        where = (torch.from_numpy(firsts[which] + starts)[None, :] + torch.arange(span)[:, None]) % self.capacity
        return _as_batch(
            {
                k: ring.index_select(0, where.reshape(-1)).view(span, self.batch_size, *ring.shape[1:])
                for k, ring in self._ring.items()
            }
        )

    def episodes(self) -> list[dict[str, Tensor]]:
        """The stored episodes, oldest first, as copies (the oldest without the entries overwritten)."""
        return [{k: self._ring[k][self._positions(start, size)] for k in KEYS} for start, size in self._spans]

    def state_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes(),
            "num_episodes": self.num_episodes,
            "capacity": self.capacity,
            "head_cut": self._head_cut,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._ring, self._spans, self._write, self._entries = {}, deque(), 0, 0
        for episode in state["episodes"]:
            self.add(episode)
        self.num_episodes = int(state["num_episodes"])
        # checkpoints older than the head cut hold no head_cut: their episodes are all whole
        self._head_cut = self._head_cut or bool(state.get("head_cut", False))
