"""Preemption: a scheduler's signal makes a run checkpoint at once and exit, to be resumed.

SLURM, Kubernetes and most schedulers send SIGTERM (or a signal chosen for the purpose, such as
SLURM's ``--signal=USR1@60``) some seconds before they kill a job. While a run trains, those
signals only set a flag. The loop looks at it after every environment step:
- where the environment can save the middle of an episode (dm_control, HumanoidBench), it
  writes a checkpoint at once;
- otherwise (a Gymnasium environment), it does so at the end of the current episode.
Then it records ``preempted.json`` in the run directory and exits with :data:`PREEMPTED_EXIT`.
``resume=true`` continues to the same end as a run never interrupted.

A second signal of the same kind, while the first is being handled, falls back to the signal's
default action (for SIGTERM, an immediate exit), so that a double kill still kills; one of
another kind waits for the same checkpoint. A repeat within :data:`REPEAT_WINDOW` seconds of the
first is taken as the same request: a scheduler that signals every process of a job (SLURM) and a
sweep that passes the signal on to its runs deliver it twice within a second or two.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

# sysexits' EX_TEMPFAIL: "a temporary failure; the user is invited to retry" (requeue and resume)
PREEMPTED_EXIT = 75
PREEMPTED_FILE = "preempted.json"


class Preempted(Exception):
    """The run was checkpointed and stopped on a scheduler's signal."""

    def __init__(self, signal_name: str, step: int, checkpoint: Path, unit: str = "step") -> None:
        super().__init__(
            f"preempted by {signal_name} at {unit} {step}; checkpoint {checkpoint} written: continue with resume=true"
        )
        self.signal_name, self.step, self.checkpoint = signal_name, step, checkpoint


# seconds after a first signal in which the same signal again is the same request, not a second kill
REPEAT_WINDOW = 5.0


class PreemptionGuard:
    """While entered, the given signals set :attr:`requested` (the signal's name) instead of
    ending the process. Installed only in the main thread, where Python delivers signals."""

    def __init__(self, signals: list[signal.Signals]) -> None:
        self.signals, self.requested = signals, ""
        self._previous: dict[signal.Signals, Any] = {}
        self._first = 0.0

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        sig = signal.Signals(signum)
        if self.requested == sig.name and time.monotonic() - self._first < REPEAT_WINDOW:
            return  # the scheduler's and the sweep's copies of one request
        if self.requested == sig.name:  # the same signal again, later: its default action, now
            signal.signal(sig, signal.SIG_DFL)
            signal.raise_signal(sig)
            return
        # a first signal, or another kind after it (SLURM: USR1 ahead, then TERM at the limit):
        # the checkpoint under way is what both ask for
        if not self.requested:
            self.requested, self._first = sig.name, time.monotonic()

    def __enter__(self) -> PreemptionGuard:
        if threading.current_thread() is threading.main_thread():
            for sig in self.signals:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def record(run_dir: Path, signal_name: str, step: int, mid_episode: bool) -> None:
    """``preempted.json``: when, by which signal, at which step, and whether mid-episode."""
    (run_dir / PREEMPTED_FILE).write_text(
        json.dumps({"signal": signal_name, "step": step, "mid_episode": mid_episode, "time": time.time()}, indent=2)
        + "\n"
    )
