"""Run a sweep on Ray: each run is a Ray task that declares its CPUs and GPUs.

Locally (no ``address``) a Ray instance is started on this machine; on a cluster pass its
address (``ray start --head`` on one node, ``ray start --address=HEAD:6379`` on the others, e.g.
inside a SLURM allocation; see docs/sweeps.md). Skipping, resuming and failure isolation are the
local engine's: a task runs :func:`flatwm.experiments.local.execute`. A task whose worker
dies fails only its run (the reason in its ``failure.txt``); SIGINT or SIGTERM cancels the
queued and running tasks (their last checkpoints stay) and writes ``status.json``.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable, Iterable

from flatwm.experiments.local import (
    Outcome,
    execute,
    record_death,
    split_done,
    stop_signals,
    with_threads,
    write_summary,
)
from flatwm.experiments.spec import Run


def run_ray(
    runs: Iterable[Run],
    threads_per_run: int,
    gpus_per_run: float = 0.0,
    retries: int = 0,
    address: str | None = None,
    report: Callable[[Outcome, int, int], None] | None = None,
    progress: Callable[[set[str]], None] | None = None,
    every: float = 60.0,
) -> list[Outcome]:
    """As :func:`flatwm.experiments.local.run_local`, each run a Ray task."""
    if threads_per_run < 1 or retries < 0:  # Ray reserves whole CPUs; no attempt would be made
        raise ValueError(
            f"run_ray needs threads >= 1 and retries >= 0, got threads={threads_per_run}, retries={retries}"
        )
    try:
        import ray
    except ImportError as err:
        raise ImportError("--engine ray needs Ray: pip install 'flatwm[cluster]'") from err
    runs = list(runs)
    todo, outcomes = split_done(runs, report)
    if todo:
        started = not ray.is_initialized()
        if started:
            if address:
                ray.init(address=address)
            else:
                ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
        try:
            task = ray.remote(num_cpus=threads_per_run, num_gpus=gpus_per_run, max_retries=0)(execute)
            pending = {task.remote(with_threads(r, threads_per_run), retries): r for r in todo}
            with stop_signals() as stopped:  # after ray.init, which sets handlers of its own
                last = time.monotonic()
                while pending and not stopped:
                    # a short timeout: a stop signal is acted on within a second
                    done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                    for ref in done:
                        run = pending.pop(ref)
                        try:
                            outcome = ray.get(ref)
                        except Exception as err:  # noqa: BLE001 - a lost worker or node fails only its run
                            outcome = record_death(run, f"the Ray task of this run died: {err!r}")
                        outcomes.append(outcome)
                        last = time.monotonic()
                        if report:
                            report(outcome, len(outcomes), len(runs))
                    if progress and time.monotonic() - last >= every:
                        progress({o.run.id for o in outcomes})
                        last = time.monotonic()
                if stopped:
                    name = signal.Signals(stopped[0]).name
                    for ref, run in pending.items():
                        ray.cancel(ref, force=True)  # kills its worker: the last checkpoint stays
                        outcomes.append(Outcome(run, "stopped", error=f"stopped by {name}"))
        finally:
            if started:
                ray.shutdown()
    write_summary(runs, outcomes)
    return outcomes
