"""Checkpoints written atomically: a crash mid-write leaves the previous one intact."""

from __future__ import annotations

import os
import pickle
import shutil
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, Any

import torch

CHECKPOINT = "checkpoint.pt"
# what loading a damaged or foreign checkpoint can raise (sweeps and diagnose report it and go on)
UNREADABLE = (OSError, EOFError, RuntimeError, ValueError, KeyError, TypeError, pickle.UnpicklingError)


class CheckpointError(ValueError, RuntimeError):
    """A checkpoint that cannot be read (empty, truncated, corrupt, or not flatwm's). A RuntimeError
    too, as torch's own read errors are, so that callers catching those still catch it."""


# what every flatwm checkpoint holds
KEYS = ("config", "agent", "loop")


def write_atomic(
    path: Path, fill: Callable[[IO[Any]], Any], what: str, kept: Callable[[], str], mode: str = "wb"
) -> None:
    """Write ``path`` through ``fill(file)`` into a temporary file beside it, synced, then renamed over
    it: however the write fails, the previous file stays and no partial file is left beside it. A
    disk error (no space, quota, read-only, I/O) is an OSError naming ``what``, the path and
    ``kept()`` (what is left), not the writer's own message. Checkpoints, their copies, datasets, a
    collection's partial file and reports are all written so."""
    tmp = path.with_name(path.name + ".tmp")
    handling = sys.exc_info()[1]  # an error being handled already is not this write's
    try:
        with tmp.open(mode, **({"newline": ""} if "b" not in mode else {})) as f:
            fill(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:  # an interrupt or a write error: the previous file stays, no torn one beside it
        tmp.unlink(missing_ok=True)
        disk = os_error_in(err, stop=handling)
        if disk is not None and not isinstance(err, KeyboardInterrupt):
            named = f"{what} {path}" if what else str(path)
            raise OSError(disk.errno, f"cannot write {named}: {disk.strerror}; {kept()}") from None
        raise


def save(path: Path, state: dict[str, Any], what: str = "checkpoint") -> None:
    """Write ``state`` to ``path`` atomically (:func:`write_atomic`)."""
    write_atomic(
        path,
        lambda f: torch.save(state, f),
        what,
        lambda: f"the previous {what} is kept" if path.exists() else f"there was no earlier {what}",
    )


def check_env_layout(state: dict[str, Any], env: Any, path: Path) -> None:
    """Refuse a checkpoint written for another version of its environment's action layout (an env
    with a ``layout_version``: HumanoidBench's), whose actions would drive other actuators. A
    checkpoint from before the versions were recorded has version 1."""
    current = getattr(env, "layout_version", None)
    if current is None:
        return
    saved = state.get("env_layout") or 1
    if saved != current:
        layouts = getattr(env, "layouts", {})
        raise ValueError(
            f"{path} was written for {env.name}'s layout {saved} ({layouts.get(saved, 'unknown')}); this flatwm has "
            f"layout {current} ({layouts.get(current, '')}): its policy's actions would mean other joint targets. "
            f"Use the flatwm that wrote it ({state.get('flatwm', 'before 0.3')})"
        )


def kept_name(step: int) -> str:
    """The file name of the copy ``keep_checkpoints`` keeps for ``step``."""
    return f"checkpoint_{step}.pt"


def copy(src: Path, dst: Path, what: str = "checkpoint copy") -> None:
    """Copy ``src`` to ``dst`` atomically (:func:`write_atomic`)."""

    def fill(f: IO[bytes]) -> None:
        with src.open("rb") as source:
            shutil.copyfileobj(source, f)

    write_atomic(dst, fill, what, lambda: f"{src} is kept")


def os_error_in(err: BaseException, stop: BaseException | None = None) -> OSError | None:
    """The operating system's error behind ``err``: itself, or the one it was raised from or
    during (torch's writer reports a full disk as "unexpected pos", with the OSError as context),
    looking no further back than ``stop``."""
    seen: set[int] = set()
    at: BaseException | None = err
    while at is not None and at is not stop and id(at) not in seen:
        if isinstance(at, OSError) and at.errno is not None:
            return at
        seen.add(id(at))
        at = at.__cause__ or at.__context__
    return None


def read(path: Path, mmap: bool = False) -> Any:
    """Whatever ``path`` holds (a flatwm checkpoint, or e.g. an official TD-MPC2 file); an
    unreadable file is a :class:`CheckpointError` naming it. ``mmap=True`` maps tensors instead of
    reading them, for a cheap look at the counters of a checkpoint that holds a large replay."""
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        # our own files hold numpy RNG states and plain Python objects besides tensors
        return torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
    except (RuntimeError, EOFError, pickle.UnpicklingError, ValueError, AttributeError, ImportError) as err:
        why = str(err).splitlines()[0].split(". ")[0]  # torch's messages run on for lines
        raise CheckpointError(
            f"cannot read checkpoint {path} ({path.stat().st_size} bytes; empty, truncated or corrupt): {why}"
        ) from None


def check(state: Any, path: Path) -> dict[str, Any]:
    """``state`` if it is a flatwm checkpoint, else a :class:`CheckpointError` naming ``path``."""
    if not isinstance(state, dict) or any(k not in state for k in KEYS):
        raise CheckpointError(f"{path} is not a flatwm checkpoint (it lacks {', '.join(KEYS)})")
    return state


def load(path: Path, mmap: bool = False) -> dict[str, Any]:
    """The flatwm checkpoint at ``path`` (see :func:`read` and :func:`check`)."""
    return check(read(path, mmap), path)


# what a resumed run may change: how it runs, not what it computes; run_dir too, as the checkpoint
# is found there, so that a run moved, copied or reached by another spelling of its path resumes
FREE_KEYS = (
    "resume",
    "keep_checkpoints",
    "progress",
    "device",
    "threads",
    "cpu_kernels",
    "preempt_signal",
    "enable_wandb",
    "save_video",
    "run_dir",
    "divergence_guard",
)


def config_changes(
    saved: dict[str, Any], given: dict[str, Any], defaults: dict[str, Any], ignore: Iterable[str]
) -> dict[str, tuple[Any, Any]]:
    """The keys of ``given`` (less ``ignore``) whose value differs from the saved config's, as
    key -> (saved, given). A key the saved config lacks came into flatwm after it was written:
    the run had its default."""
    skip = set(ignore)
    return {
        k: (saved.get(k, defaults.get(k)), v)
        for k, v in given.items()
        if k not in skip and saved.get(k, defaults.get(k)) != v
    }


def refuse_changed_config(saved: dict[str, Any], given: dict[str, Any], defaults: dict[str, Any]) -> None:
    """Refuse to resume a checkpoint with a config that differs from the one it was written with
    (in anything but ``FREE_KEYS``)."""
    changed = config_changes(saved, given, defaults, FREE_KEYS)
    if changed:
        raise ValueError(f"resume=true with a config that differs from the checkpoint's: {changed} (saved, given)")


def unreadable(path: Path, err: BaseException) -> str:
    """A one-line account of a checkpoint that cannot be loaded."""
    return f"unreadable checkpoint {path}: {(str(err).strip().splitlines() or [type(err).__name__])[0]}"
