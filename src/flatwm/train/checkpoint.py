"""Checkpoints written atomically: a crash mid-write leaves the previous one intact."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

CHECKPOINT = "checkpoint.pt"


def save(path: Path, state: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load(path: Path, mmap: bool = False) -> dict[str, Any]:
    """The checkpoint's contents; ``mmap=True`` maps tensors instead of reading them, for a cheap
    look at the counters of a checkpoint that holds a large replay buffer."""
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    # our own files hold numpy RNG states and plain Python objects besides tensors
    return torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)


# what a resumed run may change: how it runs, not what it computes
FREE_KEYS = ("resume", "progress", "device", "threads", "enable_wandb", "save_video")


def refuse_changed_config(saved: dict[str, Any], given: dict[str, Any], defaults: dict[str, Any]) -> None:
    """Refuse to resume a checkpoint with a config that differs from the one it was written with.
    A key the checkpoint lacks came into flatwm after it was written: the run had its default."""
    changed = {
        k: (saved.get(k, defaults.get(k)), v)
        for k, v in given.items()
        if k not in FREE_KEYS and saved.get(k, defaults.get(k)) != v
    }
    if changed:
        raise ValueError(f"resume=true with a config that differs from the checkpoint's: {changed} (saved, given)")
