"""Regenerate torchrl_slice_sampler.json: which windows the official TD-MPC2 replay draws.

The official buffer (tdmpc2/common/buffer.py, torchrl 0.8.1 as its environment pins) is a
LazyTensorStorage ring of ``capacity`` steps with a SliceSampler over the ``episode`` key
(strict_length=True), num_slices = batch size, slices of horizon + 1. This fills one such
buffer with episodes of unequal lengths, among them one shorter than a window and enough to
overwrite the start of the oldest, and counts the drawn windows by (episode, offset of the
window's first entry within its episode). Needs torchrl and tensordict; the test does not:

    python tests/data/torchrl_slice_sampler.py   # writes tests/data/torchrl_slice_sampler.json
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import torch
import torchrl
from tensordict import TensorDict
from torchrl.data.replay_buffers import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SliceSampler

CAPACITY, HORIZON, BATCH, BATCHES, SEED = 64, 3, 256, 400, 0
EPISODE_ENTRIES = [21, 3, 30, 9, 12]  # 75 entries into 64: the first 11 of episode 0 are overwritten


def main() -> None:
    torch.manual_seed(SEED)
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(CAPACITY),
        sampler=SliceSampler(
            num_slices=BATCH, end_key=None, traj_key="episode", truncated_key=None, strict_length=True
        ),
        batch_size=BATCH * (HORIZON + 1),
    )
    for i, n in enumerate(EPISODE_ENTRIES):
        buffer.extend(
            TensorDict({"episode": torch.full((n,), i, dtype=torch.int64), "offset": torch.arange(n)}, batch_size=[n])
        )
    counts: Counter[str] = Counter()
    for _ in range(BATCHES):
        td = buffer.sample().view(-1, HORIZON + 1)  # as the official sample(): (B, H + 1) before its permute
        assert bool((td["episode"] == td["episode"][:, :1]).all()), "a window crossed episodes"
        assert bool((td["offset"] == td["offset"][:, :1] + torch.arange(HORIZON + 1)).all())
        counts.update(f"{e}:{o}" for e, o in zip(td["episode"][:, 0].tolist(), td["offset"][:, 0].tolist()))
    out = {
        "torchrl": torchrl.__version__,
        "capacity": CAPACITY,
        "horizon": HORIZON,
        "episode_entries": EPISODE_ENTRIES,
        "draws": BATCH * BATCHES,
        "counts": dict(sorted(counts.items(), key=lambda kv: tuple(map(int, kv[0].split(":"))))),
    }
    path = Path(__file__).with_suffix(".json")
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}: {len(counts)} windows drawn")


if __name__ == "__main__":
    main()
