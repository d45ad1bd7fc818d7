"""Settings for the whole suite. Under pytest-xdist (``make test`` runs two workers on a 2-core
machine), each worker computes with one torch thread, as do the processes it starts: two workers
of several threads each would spin-wait for each other's cores."""

from __future__ import annotations

import os

if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ["OMP_NUM_THREADS"] = "1"  # for the subprocesses and sweep workers a test starts
    import torch

    torch.set_num_threads(1)
