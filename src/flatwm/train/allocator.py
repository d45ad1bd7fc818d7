"""Keep freed memory in the process on glibc Linux, for CPU training.

glibc hands every allocation above a (dynamic, at most 32 MiB) threshold straight back to the
operating system when it is freed, so each update's large activations are page-faulted in again,
zero-filled, on every step. Raising the mmap and trim thresholds to 1 GiB keeps that memory for
reuse: measured here, TWISTER's paper-size world-model step went from 6.2-7.4 s to 4.3-6.0 s on
two cores (``benchmarks/results/twister.json``). The cost is a resident set that does not
shrink between updates. Elsewhere (macOS, musl, Windows) this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
THRESHOLD = 1 << 30


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds; True when it took effect."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(M_MMAP_THRESHOLD, THRESHOLD)) and bool(libc.mallopt(M_TRIM_THRESHOLD, THRESHOLD))
    except (OSError, AttributeError):
        return False
