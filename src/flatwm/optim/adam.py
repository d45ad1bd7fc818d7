"""Adam as the agents use it: torch's fused kernel wherever torch has one for the device.

The default ``torch.optim.Adam`` on the CPU updates each parameter with seven passes over it
(moments, square root, division, step), each a separate kernel over memory that does not fit in
cache; the fused kernel makes one pass per parameter, about 3x faster here (12 ms against 35 ms
for a model-size-1 TD-MPC2, one thread). It computes the same update up to the order of
rounding: after 20 steps a few weights in a thousand differ from the per-tensor loop (which the
official TD-MPC2 runs on the CPU) by an ulp or two, and the official-code oracle still agrees to
1e-15 in float64. Where torch has no fused kernel for the device or dtype, the default is used.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch

FLOATS = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
# torch 2.4 added the CPU kernel; the package accepts torch 2.3, where only CUDA has one
FUSED_DEVICES = ("cuda", "cpu") if torch.__version__ >= "2.4" else ("cuda",)


def _params(params: Iterable[Any]) -> list[Any]:
    return [q for p in params for q in (p["params"] if isinstance(p, dict) else [p])]


def adam(params: Iterable[Any], **kwargs: Any) -> torch.optim.Adam:
    """``torch.optim.Adam(params, **kwargs)``, fused when every parameter's device and dtype allow."""
    params = list(params)
    flat = _params(params)
    fused = bool(flat) and all(p.device.type in FUSED_DEVICES and p.dtype in FLOATS for p in flat)
    return torch.optim.Adam(params, fused=fused or None, **kwargs)
