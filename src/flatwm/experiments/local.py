"""Run a sweep on this machine: a pool of worker processes, one run each at a time.

Each run's state is read from its directory, so a second invocation picks up where the first
stopped: a complete run is skipped, a run with a checkpoint is resumed, a failed run is tried
again (its traceback kept in ``failure.txt``), and a failure never stops the other runs.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import time
import traceback
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flatwm.experiments.spec import Run
from flatwm.train import checkpoint

STATUS_FILE = "status.json"


@dataclass
class Outcome:
    run: Run
    status: str  # complete | failed | skipped
    seconds: float = 0.0
    error: str = ""
    attempts: int = 0


def run_state(run_dir: Path) -> str:
    """``complete``, ``resumable`` (a checkpoint to continue from), ``failed`` or ``new``."""
    path = run_dir / checkpoint.CHECKPOINT
    if path.exists():
        try:
            return "complete" if checkpoint.load(path, mmap=True)["loop"]["complete"] else "resumable"
        except (OSError, RuntimeError, KeyError, EOFError) as err:  # a torn file: start over
            (run_dir / "failure.txt").write_text(f"unreadable checkpoint, restarting: {err}\n")
            path.unlink()
            return "new"
    return "failed" if (run_dir / "failure.txt").exists() else "new"


def execute(run: Run, retries: int) -> Outcome:
    """One run, in the current process, with up to ``retries`` further attempts."""
    from flatwm.train.run import train

    start = time.perf_counter()
    error = ""
    for attempt in range(retries + 1):
        state = run_state(run.run_dir)
        if state == "complete":
            return Outcome(run, "complete", time.perf_counter() - start, attempts=attempt)
        cfg = run.config()
        cfg.resume = state == "resumable"
        if state in ("new", "failed") and run.run_dir.exists():
            _clear_partial(run.run_dir)
        try:
            train(cfg)
        except Exception:  # noqa: BLE001 - isolate the run, record why, let the others go on
            error = traceback.format_exc()
            run.run_dir.mkdir(parents=True, exist_ok=True)
            (run.run_dir / "failure.txt").write_text(f"attempt {attempt + 1}\n{error}")
            continue
        (run.run_dir / "failure.txt").unlink(missing_ok=True)
        return Outcome(run, "complete", time.perf_counter() - start, attempts=attempt + 1)
    return Outcome(run, "failed", time.perf_counter() - start, error=error, attempts=retries + 1)


def _clear_partial(run_dir: Path) -> None:
    """Logs of a run that died before its first checkpoint: nothing to resume, so start clean."""
    for name in ("eval.csv", "train.csv", "value_error.csv", "config.json", "meta.json"):
        (run_dir / name).unlink(missing_ok=True)


def last_step(run_dir: Path) -> int:
    """The step of the run's last logged episode (0 before its first)."""
    path = run_dir / "train.csv"
    if not path.exists():
        return 0
    with path.open() as f:
        lines = f.read().splitlines()
    if len(lines) < 2:
        return 0
    header, last = lines[0].split(","), lines[-1].split(",")
    return int(float(last[header.index("step")])) if "step" in header and len(last) == len(header) else 0


def progress_table(runs: list[Run], finished: set[str], steps: dict[str, int]) -> str:
    """One line per unfinished run: its progress (from its train.csv) and label."""
    waiting = [r for r in runs if r.id not in finished]
    lines = [f"progress: {len(finished)} of {len(runs)} finished"]
    for r in waiting:
        done, total = last_step(r.run_dir), steps.get(r.id, 0)
        bar = f"{done:>9d}/{total:<9d} {100 * done / total:5.1f}%" if total else f"{done:>9d}"
        lines.append(f"  {r.id}  {bar}  {r.label()}")
    return "\n".join(lines)


def default_workers(threads_per_run: int) -> int:
    return max(1, (os.cpu_count() or 1) // max(threads_per_run, 1))


def run_local(
    runs: Iterable[Run],
    workers: int,
    threads_per_run: int,
    retries: int = 0,
    report: Callable[[Outcome, int, int], None] | None = None,
    progress: Callable[[set[str]], None] | None = None,
    every: float = 60.0,
) -> list[Outcome]:
    """Run everything not complete yet; ``report(outcome, done, total)`` after each run, and
    ``progress(finished_ids)`` every ``every`` seconds in which no run finished."""
    runs = list(runs)
    todo, outcomes = split_done(runs, report)
    total = len(runs)
    if not todo:
        return outcomes
    ctx = mp.get_context("spawn")  # a fresh interpreter per worker: no shared torch or env state
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        pending: dict[Future, Run] = {pool.submit(execute, with_threads(r, threads_per_run), retries): r for r in todo}
        while pending:
            finished, _ = wait(pending, timeout=every if progress else None, return_when=FIRST_COMPLETED)
            if not finished and progress:
                progress({o.run.id for o in outcomes})
            for future in finished:
                run = pending.pop(future)
                try:
                    outcome = future.result()
                except Exception as err:  # noqa: BLE001 - a worker that died (e.g. killed) fails only its run
                    outcome = Outcome(run, "failed", error=repr(err))
                outcomes.append(outcome)
                if report:
                    report(outcome, len(outcomes), total)
    write_summary(runs, outcomes)
    return outcomes


def split_done(runs: list[Run], report: Callable[[Outcome, int, int], None] | None) -> tuple[list[Run], list[Outcome]]:
    """The runs still to do, and a ``skipped`` outcome (reported) for each complete one."""
    todo = [r for r in runs if run_state(r.run_dir) != "complete"]
    skipped = [Outcome(r, "skipped") for r in runs if r not in todo]
    for i, o in enumerate(skipped):
        if report:
            report(o, i + 1, len(runs))
    return todo, skipped


def with_threads(run: Run, threads: int) -> Run:
    """The run with its torch thread count set (train() applies it), unless the spec set one."""
    if "threads" in run.overrides:
        return run
    return dataclasses.replace(run, overrides={**run.overrides, "threads": threads})


def write_summary(runs: list[Run], outcomes: list[Outcome]) -> None:
    """``status.json`` beside the runs: each run's id, label, directory and last outcome."""
    if not runs:
        return
    root = runs[0].run_dir.parents[3]
    by_id = {o.run.id: o for o in outcomes}
    rows: list[dict[str, Any]] = []
    for r in runs:
        o = by_id.get(r.id)
        rows.append(
            {
                "id": r.id,
                "label": r.label(),
                "run_dir": str(r.run_dir),
                "status": o.status if o else run_state(r.run_dir),
                "seconds": o.seconds if o else None,
                "error": (o.error.strip().splitlines() or [""])[-1] if o and o.error else "",
            }
        )
    (root / STATUS_FILE).write_text(json.dumps(rows, indent=2) + "\n")
