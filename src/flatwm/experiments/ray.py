"""Run a sweep on Ray: each run is a Ray task that declares its CPUs and GPUs.

Locally (no ``address``) a Ray instance is started on this machine; on a cluster pass its
address (``ray start --head`` on one node, ``ray start --address=HEAD:6379`` on the others, e.g.
inside a SLURM allocation; see the README). Skipping, resuming and failure isolation are the
local engine's: a task runs :func:`flatwm.experiments.local.execute`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable

from flatwm.experiments.local import Outcome, execute, split_done, with_threads, write_summary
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
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=every if progress else None)
                if not done:
                    if progress:
                        progress({o.run.id for o in outcomes})
                    continue
                run = pending.pop(done[0])
                try:
                    outcome = ray.get(done[0])
                except Exception as err:  # noqa: BLE001 - a lost worker or node fails only its run
                    outcome = Outcome(run, "failed", error=repr(err))
                outcomes.append(outcome)
                if report:
                    report(outcome, len(outcomes), len(runs))
        finally:
            if started:
                ray.shutdown()
    write_summary(runs, outcomes)
    return outcomes
