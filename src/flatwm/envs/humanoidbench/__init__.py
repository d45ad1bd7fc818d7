"""A HumanoidBench-style suite on the Unitree H1, with two Shadow hands (``h1hand-<task>``) or
without (``h1-<task>``), assembled offline from pip packages (see ``robot.py``): HumanoidBench's
task definitions on MuJoCo 4: the 11 tasks of the paper's suite."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from flatwm.envs.humanoidbench.env import ROBOTS, HumanoidBenchEnv  # noqa: E402
from flatwm.envs.humanoidbench.tasks import TASKS  # noqa: E402


def task_names() -> list[str]:
    return sorted(f"{robot}-{task}" for robot in ROBOTS for task in TASKS)


def make(name: str, seed: int) -> HumanoidBenchEnv:
    robot, _, task = name.partition("-")
    return HumanoidBenchEnv(robot, task, seed)


__all__ = ["HumanoidBenchEnv", "TASKS", "make", "task_names"]
