"""Whether a run directory's writer lock is held, tested without taking it for long.

The training process holds an exclusive ``flock`` on ``<run_dir>/.lock`` for the run's life; the
OS drops it when that process dies, so a killed run never stays locked. A sweep tests the lock
before it starts a run and leaves a locked run alone.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

# the file the training process flocks (must match the name train() uses)
RUN_LOCK_FILE = ".lock"


def lock_held(run_dir: Path) -> bool:
    """True if another open file description holds ``run_dir``'s lock (this process's included)."""
    path = run_dir / RUN_LOCK_FILE
    try:
        fd = os.open(path, os.O_RDONLY)  # never created here: testing must write nothing
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # closing drops the probe's own lock at once
    return False
