"""Run logs: CSV files that a report can read anywhere, plus TensorBoard and W&B when present."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def read_rows(path: Path) -> list[dict[str, str]]:
    """The complete rows of a run's CSV log (none when the file is missing or empty).

    A process killed while appending a row leaves a last line without its line end: that torn
    line is left out with a warning naming the file, and every complete row is read. Every reader
    of run logs (reports, resumes, sweeps) goes through here."""
    if not path.exists():
        return []
    text = _text(path)
    cut = _torn_tail(text)
    if cut is not None:
        warnings.warn(
            f"{path}: its last line is incomplete (a write was cut off); read up to the last whole row", stacklevel=2
        )
        text = text[:cut]
    return list(csv.DictReader(io.StringIO(text, newline="")))


def last_logged(path: Path, key: str) -> int:
    """``key`` of the last whole row of a run's CSV log, as an int (0 when there is none or it is not a
    number). No warning for a torn last row: a run being written, or killed, is this reader's normal case."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        rows = read_rows(path)
    try:
        return int(float(rows[-1][key])) if rows else 0
    except (KeyError, TypeError, ValueError):
        return 0


def kept_logs(run_dir: Path) -> tuple[str, str]:
    """What an online run's directory holds when its checkpoint is gone (a committed study keeps only
    its CSV and JSON files; a user may delete checkpoints for space): ``("complete", why)`` where the
    run finished, ``("kept", why)`` where it logged past its first periodic checkpoint without
    finishing (it had a checkpoint, since deleted: it can neither resume nor start again without
    clearing its logs), else ``("", "")``: a run that died before its first checkpoint, or none.
    Finished: meta.json's ``complete`` where the run wrote one; for runs from before it did,
    train.csv reaching the budget (the loops log the last episode after the final evaluation)."""
    try:
        cfg = json.loads((run_dir / "config.json").read_text())
        steps, every = int(cfg["steps"]), int(cfg.get("checkpoint_freq", 0))
    except (OSError, ValueError, KeyError, TypeError):
        return "", ""
    try:
        complete = json.loads((run_dir / "meta.json").read_text()).get("complete")
    except (OSError, ValueError, AttributeError):
        complete = None
    step = last_logged(run_dir / "train.csv", "step")
    if complete is True or (complete is None and steps > 0 and step >= steps):
        return "complete", f"{run_dir} holds a complete run kept without its checkpoint (train.csv to step {step})"
    if every > 0 and step >= every:
        return "kept", (
            f"{run_dir}: its train.csv reaches step {step} of {steps} but it holds no checkpoint to resume from "
            "(deleted?); kept as it is: move it away to train it again"
        )
    return "", ""


def _text(path: Path) -> str:
    with path.open(newline="") as f:  # line ends as written: csv writes \r\n
        return f.read()


def _torn_tail(text: str) -> int | None:
    """Where the torn last line of a CSV text starts, or None when it ends with a whole line."""
    if not text or text.endswith("\n"):
        return None
    return text.rfind("\n") + 1


class CSVLog:
    """Rows appended to one CSV file; a row with new columns rewrites the header to the union."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.columns: list[str] = []
        if path.exists() and path.stat().st_size:
            with path.open(newline="") as f:
                self.columns = next(csv.reader(f), [])
            if _torn_tail(_text(path)) is not None:  # appending would glue onto it
                self._rewrite(self.rows())

    def rows(self) -> list[dict[str, str]]:
        return read_rows(self.path)

    def __len__(self) -> int:
        return len(self.rows())

    def write(self, row: Mapping[str, Any]) -> None:
        try:
            new = [k for k in row if k not in self.columns]
            if new or not self.path.exists():
                old = self.rows()
                self.columns += new
                self._rewrite(old)
            with self.path.open("a", newline="") as f:
                csv.DictWriter(f, self.columns, restval="").writerow({k: _plain(v) for k, v in row.items()})
        except OSError as err:  # no space, read-only, I/O: name the file; the whole rows before stay readable
            raise OSError(err.errno, f"cannot write {self.path}: {err.strerror}; its complete rows are kept") from None

    def truncate(self, n: int) -> None:
        """Keep the first ``n`` rows (a resumed run drops what came after its checkpoint)."""
        if self.columns:
            self._rewrite(self.rows()[:n])

    def _rewrite(self, rows: list[dict[str, str]]) -> None:
        """The header and ``rows``, through a temporary file: an interrupt mid-write loses no row."""
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            with tmp.open("w", newline="") as f:
                writer = csv.DictWriter(f, self.columns, restval="")
                writer.writeheader()
                writer.writerows(rows)
            os.replace(tmp, self.path)
        except BaseException:
            tmp.unlink(missing_ok=True)  # the log as it was stays; no partial copy beside it
            raise


def _plain(v: Any) -> Any:
    if isinstance(v, float) and math.isfinite(v):
        return repr(v)
    return v


class RunLogger:
    """``eval.csv``, ``train.csv`` and ``value_error.csv`` in the run directory; TensorBoard
    events when ``tensorboard`` is installed; W&B when enabled."""

    FILES = ("eval", "train", "value_error")

    def __init__(self, run_dir: Path, wandb_config: Mapping[str, Any] | None = None, resume: bool = False) -> None:
        self.csv = {name: CSVLog(run_dir / f"{name}.csv") for name in self.FILES}
        self._tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(run_dir / "tensorboard"))
        except ImportError:  # tensorboard is optional
            pass
        self._wandb = None
        if wandb_config is not None:
            try:
                import wandb
            except ImportError as err:
                raise ImportError("enable_wandb=true needs the wandb package: pip install wandb") from err
            self._wandb = wandb.init(
                project=wandb_config["project"],
                entity=wandb_config.get("entity") or None,
                name=wandb_config.get("name"),
                config=dict(wandb_config.get("config", {})),
                dir=str(run_dir),
                resume="allow" if resume else None,
                id=wandb_config.get("id"),
            )

    def counts(self) -> dict[str, int]:
        return {name: len(log) for name, log in self.csv.items()}

    def truncate(self, counts: Mapping[str, int]) -> None:
        for name, n in counts.items():
            self.csv[name].truncate(n)

    def log(self, category: str, row: Mapping[str, Any]) -> None:
        self.csv[category].write(row)
        step = int(row.get("step", 0))
        scalars = {k: v for k, v in row.items() if isinstance(v, (int, float)) and k != "step"}
        if self._tb is not None:
            for k, v in scalars.items():
                self._tb.add_scalar(f"{category}/{k}", v, step)
        if self._wandb is not None:
            self._wandb.log({f"{category}/{k}": v for k, v in scalars.items()}, step=step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
        if self._wandb is not None:
            self._wandb.finish()
