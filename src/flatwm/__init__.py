"""flatwm: sharpness-aware world-model training for model-based reinforcement learning."""

import os

# OpenMP threads that finish early spin while they wait for the others. When another process
# holds a core, the thread they wait for is descheduled and the spinning keeps it off the CPU: an
# update at model size 1 took 6.0 s with 2 threads instead of 0.58 s (benchmarks/threads.py).
# Sleeping waiters cost nothing measurable when the machine is idle. libgomp reads this once,
# when torch loads, so it is set here, before flatwm imports torch, and every sweep worker
# inherits it; a policy the caller chose is kept.
if "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ:
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"

__version__ = "0.1.0"
