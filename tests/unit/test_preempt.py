"""The preemption guard with real signals: a first one is a request, its copies within the repeat
window are the same request, another kind waits for it, and the same signal later kills."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

from flatwm.train import preempt


def test_a_signal_is_a_request_and_its_copies_and_other_kinds_wait_for_it() -> None:
    with preempt.PreemptionGuard([signal.SIGUSR1, signal.SIGTERM]) as guard:
        assert guard.requested == ""
        os.kill(os.getpid(), signal.SIGUSR1)
        assert guard.requested == "SIGUSR1"
        os.kill(os.getpid(), signal.SIGUSR1)  # the sweep's copy of the scheduler's signal, at once
        os.kill(os.getpid(), signal.SIGTERM)  # SLURM's TERM after its USR1: the same checkpoint
        assert guard.requested == "SIGUSR1"
    assert signal.getsignal(signal.SIGUSR1) is signal.SIG_DFL  # the handlers are put back


def test_the_same_signal_after_the_repeat_window_kills() -> None:
    script = textwrap.dedent(
        """
        import os, signal, time
        from flatwm.train import preempt
        preempt.REPEAT_WINDOW = 0.2
        with preempt.PreemptionGuard([signal.SIGUSR1]) as guard:
            os.kill(os.getpid(), signal.SIGUSR1)
            os.kill(os.getpid(), signal.SIGUSR1)
            print(guard.requested, flush=True)
            time.sleep(0.4)
            os.kill(os.getpid(), signal.SIGUSR1)  # a second request, later: the signal's own action
            time.sleep(5)
        print("survived", flush=True)
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == -signal.SIGUSR1, (done.returncode, done.stderr)
    assert done.stdout.split() == ["SIGUSR1"]
