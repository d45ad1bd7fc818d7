"""flatwm: sharpness-aware world-model training for model-based reinforcement learning.

The public names, importable from ``flatwm`` itself (loaded on first use, so that ``import
flatwm`` and ``flatwm --version`` stay cheap):

- SAM: :func:`sam_backward` (in place, with the model's own code), :func:`sam_objective`
  (functional), :func:`term_perturbation`, :func:`perturbed`, and the two-step optimizer :class:`SAM`;
- diagnostics: :func:`hessian_top_eigenvalues`, :func:`hessian_trace`, :func:`first_order_sharpness`,
  :func:`zeroth_order_sharpness`.

docs/api.md gives each one's contract.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.3.0"

_PUBLIC = {
    "SAM": "flatwm.optim.sam",
    "sam_backward": "flatwm.optim.sam",
    "sam_objective": "flatwm.optim.sam",
    "term_perturbation": "flatwm.optim.sam",
    "perturbed": "flatwm.optim.sam",
    "hessian_top_eigenvalues": "flatwm.diagnostics.hessian",
    "hessian_trace": "flatwm.diagnostics.hessian",
    "first_order_sharpness": "flatwm.diagnostics.sharpness",
    "zeroth_order_sharpness": "flatwm.diagnostics.sharpness",
}
__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'flatwm' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
