"""Run a sweep on this machine: a supervisor that starts one worker process per run.

Workers are forked from a server process that has imported torch and flatwm's training code
and run nothing: a worker starts in 0.05 s instead of the ~8 s a fresh interpreter spends on
those imports here (torch, and torch._dynamo, which torch imports at the first optimiser). Each
still runs in a process of its own with no torch, thread or environment state from another run,
under the supervisor's environment variables and sys.path as they are when the run starts.

Each run's state is read from its directory, so a second invocation picks up where the first
stopped: a complete run is skipped, a run with a checkpoint is resumed, a failed run is tried
again (its traceback kept in ``failure.txt``), and a failure never stops the other runs. A run
whose lock another process holds is left alone, and a checkpoint that cannot be read is
reported and kept, never deleted. A worker that dies (killed, out of memory) fails only its own
run; SIGINT or SIGTERM stops the sweep: queued runs are not started, running ones are sent
SIGTERM and checkpoint where they are, as a preempted run does (killed after a grace, their last
checkpoint then staying), and ``status.json`` is written. Workers die with the
supervisor, however it ends.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import shutil
import signal
import threading
import time
import traceback
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.connection import wait as wait_any
from pathlib import Path
from typing import Any

from flatwm.experiments.spec import Run, continued_run
from flatwm.train import checkpoint
from flatwm.train.checkpoint import UNREADABLE, unreadable
from flatwm.train.lock import LOCK, run_lock_held
from flatwm.train.logging import kept_logs, last_logged
from flatwm.train.loop import read_meta, write_meta
from flatwm.train.offline import FINAL
from flatwm.train.offline import LOG as OFFLINE_LOG
from flatwm.train.preempt import Preempted

STATUS_FILE = "status.json"
# what torch.load raises on an empty, torn or foreign file
# seconds a stopped worker gets to checkpoint and exit after SIGTERM before it is killed: under
# SLURM's default KillWait (30 s), which is what a scheduler's SIGTERM leaves the sweep
STOP_GRACE = 25.0
# a run in one of these states is not started: its outcome says why
BLOCKED = {"locked": "locked", "unreadable": "attention", "kept": "attention"}


@dataclass
class Outcome:
    run: Run
    status: str  # complete | failed | skipped | locked | attention | stopped
    seconds: float = 0.0
    error: str = ""
    attempts: int = 0


def examine(run_dir: Path, updates: int | None = None) -> tuple[str, str]:
    """The run's state and, for a run that must not be started, why: ``complete``,
    ``resumable`` (a checkpoint to continue from), ``failed``, ``new``, ``locked`` (another
    process holds its lock), ``unreadable`` (a checkpoint that cannot be loaded; kept) or ``kept``
    (logs past a checkpoint that is gone; kept). A complete run kept without its checkpoint (a
    committed study) is ``complete``: it is skipped, never cleared and trained again.
    ``updates``: an offline run's budget, which a finished checkpoint with fewer has not met."""
    if run_lock_held(run_dir):
        return "locked", f"another process holds {run_dir / LOCK}"
    path = run_dir / checkpoint.CHECKPOINT
    if not path.exists():
        if (run_dir / FINAL).exists():
            return "complete", ""  # an offline run kept without its checkpoint (a committed study)
        kept, why = kept_logs(run_dir)  # an online one: its logs say whether it finished
        if kept:
            return kept, why
        return ("failed" if (run_dir / "failure.txt").exists() else "new"), ""
    try:
        loop = checkpoint.load(path, mmap=True)["loop"]
        done = loop["complete"] and (updates is None or int(loop["update"]) >= updates)
        return ("complete" if done else "resumable"), ""
    except UNREADABLE as err:
        return "unreadable", f"{unreadable(path, err)} (kept: move the run directory away to run it again)"


def run_state(run: Run) -> str:
    return state_of(run)[0]


def state_of(run: Run) -> tuple[str, str]:
    """:func:`examine` of the run's directory, with an offline run's budget."""
    return examine(run.run_dir, run.budget() if run.command == "offline" else None)


def start_from(run: Run) -> None:
    """Copy into the run's directory the files of the run it continues (``continued_run``),
    the checkpoint last, so that it resumes from there; its meta.json says from where."""
    source = continued_run(run)
    run.run_dir.mkdir(parents=True, exist_ok=True)
    skip = {LOCK, "failure.txt", checkpoint.CHECKPOINT}
    for path in sorted(source.iterdir()):
        if path.is_file() and path.name not in skip:
            shutil.copy2(path, run.run_dir / path.name)
    meta = read_meta(run.run_dir)
    meta["continues"] = str(source)
    write_meta(run.run_dir, meta)
    partial = run.run_dir / (checkpoint.CHECKPOINT + ".partial")
    shutil.copy2(source / checkpoint.CHECKPOINT, partial)
    partial.replace(run.run_dir / checkpoint.CHECKPOINT)  # a copy cut short leaves no checkpoint


def execute(run: Run, retries: int) -> Outcome:
    """One run, in the current process, with up to ``retries`` further attempts."""
    from flatwm.train.offline import train_offline
    from flatwm.train.run import clear_run_files, train

    start = time.perf_counter()
    error = ""
    for attempt in range(retries + 1):
        state, why = state_of(run)
        if state == "complete":
            return Outcome(run, "complete", time.perf_counter() - start, attempts=attempt)
        if state in BLOCKED:
            return Outcome(run, BLOCKED[state], time.perf_counter() - start, error=why, attempts=attempt)
        cfg = run.config()
        if state in ("new", "failed") and run.run_dir.exists():
            clear_run_files(run.run_dir)  # it died before its first checkpoint: nothing to resume
        try:
            if state in ("new", "failed") and run.continues is not None:
                start_from(run)
                state = "resumable"
            cfg.resume = state == "resumable"
            (train_offline if run.command == "offline" else train)(cfg)
        except Preempted as stop:  # checkpointed on the sweep's SIGTERM: the next invocation resumes it
            return Outcome(run, "stopped", time.perf_counter() - start, error=str(stop), attempts=attempt + 1)
        except Exception:  # noqa: BLE001 - isolate the run, record why, let the others go on
            error = traceback.format_exc()
            run.run_dir.mkdir(parents=True, exist_ok=True)
            (run.run_dir / "failure.txt").write_text(f"attempt {attempt + 1}\n{error}")
            continue
        (run.run_dir / "failure.txt").unlink(missing_ok=True)
        return Outcome(run, "complete", time.perf_counter() - start, attempts=attempt + 1)
    return Outcome(run, "failed", time.perf_counter() - start, error=error, attempts=retries + 1)


def last_step(run_dir: Path) -> int:
    """The step of the run's last logged episode, or an offline run's last measured update (0 before)."""
    if (run_dir / "train.csv").exists():
        return last_logged(run_dir / "train.csv", "step")
    return last_logged(run_dir / OFFLINE_LOG, "update")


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
    grace: float = STOP_GRACE,
) -> list[Outcome]:
    """Run everything not complete yet, at most ``workers`` at once, each in a worker process of
    its own; ``report(outcome, done, total)`` after each run, and ``progress(finished_ids)``
    every ``every`` seconds in which no run finished. On SIGINT or SIGTERM each running run is sent
    SIGTERM (it checkpoints at its next safe point, as a preempted run does) and killed if still
    there after ``grace`` seconds; the runs not finished get a ``stopped`` outcome."""
    if workers < 1 or retries < 0:  # no worker would ever start, or no attempt be made
        raise ValueError(f"run_local needs workers >= 1 and retries >= 0, got workers={workers}, retries={retries}")
    runs = list(runs)
    todo, outcomes = split_done(runs, report)
    total = len(runs)
    queue = deque(todo)
    ctx = worker_context()
    live: dict[Connection, tuple[Any, Run]] = {}
    # every worker gets the read end; it sees EOF when the supervisor closes this end or dies
    lifeline, alive = ctx.Pipe(duplex=False)

    def finish(outcome: Outcome) -> None:
        outcomes.append(outcome)
        if report:
            report(outcome, len(outcomes), total)

    with stop_signals() as stopped, lifeline, alive:
        last = time.monotonic()
        while (queue or live) and not stopped:
            while queue and len(live) < workers and not stopped:
                run = queue.popleft()
                state, why = state_of(run)  # again: another process may have taken it since
                if state in BLOCKED:
                    finish(Outcome(run, BLOCKED[state], error=why))
                    continue
                receive, send = ctx.Pipe(duplex=False)
                process = ctx.Process(
                    target=_worker,
                    args=(with_threads(run, threads_per_run), retries, send, lifeline, dict(os.environ)),
                )
                process.start()
                send.close()  # the worker's end: EOF here once the worker is gone, however it ended
                live[receive] = (process, run)
            # a short timeout: a stop signal is acted on within a second
            for conn in wait_any(list(live), timeout=1.0) if live else []:
                process, run = live.pop(conn)  # type: ignore[index]
                finish(_collect(conn, process, run))
                last = time.monotonic()
            if progress and time.monotonic() - last >= every:
                progress({o.run.id for o in outcomes})
                last = time.monotonic()
        if stopped:
            name = signal.Signals(stopped[0]).name
            _stop(list(live.values()), grace)
            for conn, (process, run) in live.items():
                outcome = _receive(conn, process)  # one may have finished as it was stopped
                outcomes.append(outcome or Outcome(run, "stopped", error=f"stopped by {name} while running"))
            outcomes += [Outcome(r, "stopped", error=f"stopped by {name} before it started") for r in queue]
    write_summary(runs, outcomes)
    return outcomes


@contextmanager
def stop_signals() -> Iterator[list[int]]:
    """While inside, SIGINT and SIGTERM are recorded in the yielded list instead of ending the
    process, so the caller can stop its workers and write its status first."""
    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        yield got
        return
    previous = {s: signal.signal(s, lambda signum, _frame: got.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield got
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


# imported once by the fork server; a suite's simulator is not (dm_control picks its renderer
# from MUJOCO_GL as it is imported), nor is anything a run's env.import names
PRELOAD = ["flatwm.train.run", "flatwm.train.offline", "torch._dynamo"]


def worker_context() -> Any:
    """The multiprocessing context workers start from: a fork server where the platform has one."""
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)
    return ctx


def _worker(run: Run, retries: int, send: Connection, supervisor: Connection, environ: dict[str, str]) -> None:
    """A worker process: dies with the supervisor, runs ``run``, sends back the outcome."""
    os.setpgrp()  # its own group: a terminal's Ctrl-C reaches the supervisor, which stops it
    _die_with(supervisor)
    # the fork server's variables are those of when it started (multiprocessing sets sys.path);
    # only what torch read as it was imported there (OMP_*, MKL_*) stays as it was then
    os.environ.clear()
    os.environ.update(environ)
    send.send(execute(run, retries))
    send.close()


def _die_with(supervisor: Connection) -> None:
    """SIGTERM this process when the supervisor ends, however it ends: ``supervisor`` is the read
    end of a pipe only the supervisor can write to, and it reads EOF once the supervisor is gone
    (its parent is the fork server, which outlives it until its workers exit)."""

    def watch() -> None:
        with suppress(EOFError):
            supervisor.recv()  # nothing is ever sent
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, daemon=True).start()


def _collect(conn: Connection, process: Any, run: Run) -> Outcome:
    """The outcome a worker sent; if it died without one, a failure recorded in its failure.txt."""
    outcome = _receive(conn, process)
    if outcome is not None:
        return outcome
    code = process.exitcode
    how = f"killed by {signal.Signals(-code).name}" if code < 0 else f"exited with code {code}"
    return record_death(run, f"the worker process of this run died ({how}) before reporting an outcome")


def _receive(conn: Connection, process: Any) -> Outcome | None:
    """What the worker sent, or None if it ended without sending; waits for it to exit."""
    try:
        return conn.recv() if conn.poll() else None
    except EOFError:  # it closed its end (by exiting) without sending
        return None
    finally:
        conn.close()
        process.join()


def record_death(run: Run, error: str) -> Outcome:
    """A run whose worker died: failed, with the reason in its failure.txt."""
    run.run_dir.mkdir(parents=True, exist_ok=True)
    (run.run_dir / "failure.txt").write_text(error + "\n")
    return Outcome(run, "failed", error=error)


def _stop(live: list[tuple[Any, Run]], grace: float) -> None:
    """SIGTERM each worker's process group, then SIGKILL those still there after ``grace`` seconds."""
    for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 0.0)):
        for process, _ in live:
            if process.is_alive():
                try:
                    os.killpg(process.pid, sig)  # the worker and anything it started
                except ProcessLookupError:  # not yet in its own group (or just gone)
                    with suppress(ProcessLookupError):
                        os.kill(process.pid, sig)
        deadline = time.monotonic() + wait
        for process, _ in live:
            process.join(max(0.0, deadline - time.monotonic()))


def split_done(runs: list[Run], report: Callable[[Outcome, int, int], None] | None) -> tuple[list[Run], list[Outcome]]:
    """The runs still to do, and an outcome (reported) for each that is not: ``skipped`` for a
    complete run, ``locked`` or ``attention`` for one that must not be started."""
    todo, done = [], []
    for r in runs:
        state, why = state_of(r)
        if state == "complete":
            done.append(Outcome(r, "skipped"))
        elif state in BLOCKED:
            done.append(Outcome(r, BLOCKED[state], error=why))
        else:
            todo.append(r)
    for i, o in enumerate(done):
        if report:
            report(o, i + 1, len(runs))
    return todo, done


# what a summary says of the runs in each status that is not a success
NOT_DONE = {
    "failed": "failed (tracebacks in failure.txt)",
    "attention": "need attention (an unreadable checkpoint, or logs whose checkpoint is gone; kept)",
    "locked": "left alone (another process holds the run's lock)",
    "stopped": "stopped (run the sweep again to go on)",
}
# the exit code of a sweep a signal stopped, as a shell reports a process ended by SIGINT
STOPPED_CODE = 130


def summary(outcomes: list[Outcome]) -> tuple[str, int]:
    """The sweep's one-line summary and exit code: 0 if every run is complete, 130 if a signal
    stopped it, else 1."""
    counts = Counter(o.status for o in outcomes)
    done = counts["complete"] + counts["skipped"]
    line = f"{done} of {len(outcomes)} runs complete; {counts['failed']} failed (tracebacks in failure.txt)"
    line += "".join(f"; {counts[s]} {what}" for s, what in NOT_DONE.items() if s != "failed" and counts[s])
    if counts["stopped"]:
        return f"sweep stopped: {line}", STOPPED_CODE
    return line, 0 if done == len(outcomes) else 1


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
    root.mkdir(parents=True, exist_ok=True)  # a sweep stopped before its first run began
    by_id = {o.run.id: o for o in outcomes}
    rows: list[dict[str, Any]] = []
    for r in runs:
        o = by_id.get(r.id)
        rows.append(
            {
                "id": r.id,
                "label": r.label(),
                "run_dir": str(r.run_dir),
                "status": o.status if o else run_state(r),
                "seconds": o.seconds if o else None,
                "error": (o.error.strip().splitlines() or [""])[-1] if o and o.error else "",
            }
        )
    (root / STATUS_FILE).write_text(json.dumps(rows, indent=2) + "\n")
