"""Environments behind one small interface, made by name: ``make("dmc/dog-run", seed=1)``."""

from flatwm.envs.base import Env
from flatwm.envs.registry import SUITES, make, task_names

__all__ = ["SUITES", "Env", "make", "task_names"]
