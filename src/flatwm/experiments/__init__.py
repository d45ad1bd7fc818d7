"""Studies: sweep specs expanded into runs with stable ids, and the engines that run them."""

from flatwm.experiments.spec import Run, expand, load_spec, run_id

__all__ = ["Run", "expand", "load_spec", "run_id"]
