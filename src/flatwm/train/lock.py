"""One writer per run directory: an exclusive ``flock`` on ``<run_dir>/run.lock`` for the run's life.

The OS drops the lock when its holder's file is closed or the process dies (kill -9 included), so
a lock is never left behind. The lock file itself stays: unlinking it would let a newcomer lock a
fresh file while an old holder still locks the unlinked one.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

LOCK = "run.lock"


class RunLockedError(FileExistsError):
    """Another process is writing the run directory."""


def _try_lock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _holder(path: Path) -> str:
    try:
        pid = path.read_text().strip()
    except OSError:
        return ""
    return f" (pid {pid})" if pid else ""


@contextmanager
def hold_run_lock(run_dir: Path) -> Iterator[None]:
    """Make ``run_dir`` and hold its lock until the block ends; refuse at once if another process holds it."""
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / LOCK
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if not _try_lock(fd):
            raise RunLockedError(
                f"{run_dir} is in use by another flatwm process{_holder(path)}; wait for it to end or stop it first"
            )
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())  # for the message a second process prints
        yield
    finally:
        os.close(fd)  # releases the lock


def run_lock_held(run_dir: Path) -> bool:
    """Whether a live process holds ``run_dir``'s lock (is training it now); creates nothing."""
    try:
        fd = os.open(run_dir / LOCK, os.O_RDONLY)
    except FileNotFoundError:
        return False
    try:
        if not _try_lock(fd):
            return True
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)
