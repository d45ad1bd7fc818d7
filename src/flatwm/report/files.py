"""Every file a report writes, written whole or not at all: each goes to a temporary file beside
its place and is renamed there, so a full disk or a failed write leaves no partial file and the
report's earlier files (and an earlier report's) intact, and the error is one line naming the file."""

from __future__ import annotations

import csv
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from flatwm.train import checkpoint


def write(path: Path, fill: Callable[[IO[Any]], None], binary: bool = False) -> Path:
    """Write ``path`` through ``fill(file)`` atomically; an OSError (no space, quota, read-only, I/O)
    names it and says the report's earlier files are kept."""
    checkpoint.write_atomic(path, fill, "", lambda: "the files written before it are kept", "wb" if binary else "w")
    return path


def write_text(path: Path, text: str) -> Path:
    return write(path, lambda f: f.write(text))


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> Path:
    """``rows`` with every key any of them has, in first-seen order, as columns."""
    columns = list(dict.fromkeys(k for r in rows for k in r))

    def fill(f: IO[str]) -> None:
        writer = csv.DictWriter(f, columns, restval="")
        writer.writeheader()
        writer.writerows(rows)

    return write(path, fill)


def save_figure(fig: Any, path: Path, dpi: int = 120) -> Path:
    """A matplotlib figure as a PNG (its format named, as the temporary file's suffix does not say it)."""
    return write(path, lambda f: fig.savefig(f, dpi=dpi, format="png"), binary=True)
