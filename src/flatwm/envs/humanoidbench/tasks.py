"""HumanoidBench's tasks: reward terms, terminations, scenes and success bars, written from the
task definitions of carlosferrazza/humanoid-bench (``envs/basic_locomotion_envs.py``).

Shared terms (``tol`` is dm_control's ``rewards.tolerance``):
small_control = (4 + mean tol(actuator force, margin 10, quadratic)) / 5;
standing = tol(head z, (1.65, inf), margin 0.4125); upright = tol(torso zz, (0.9, inf), linear,
margin 1.9); move(v) = (5 tol(com vx, (v, inf), linear, margin v) + 1) / 6;
dont_move = mean tol(com vxy, margin 2).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from dm_control.utils.rewards import tolerance

STAND_HEIGHT = 1.65
WALK_SPEED, RUN_SPEED = 1.0, 5.0

Terms = dict[str, float]


def small_control(data: Any) -> float:
    return float((4 + tolerance(data.actuator_force, margin=10, value_at_margin=0, sigmoid="quadratic").mean()) / 5)


def standing(data: Any, height: float = STAND_HEIGHT) -> float:
    return float(tolerance(data.site("head").xpos[2], bounds=(height, float("inf")), margin=height / 4))


def upright(data: Any, low: float = 0.9) -> float:
    zz = data.body("torso_link").xmat[8]
    return float(tolerance(zz, bounds=(low, float("inf")), sigmoid="linear", margin=1.9, value_at_margin=0))


def com_velocity(data: Any) -> np.ndarray:
    return data.sensor("pelvis_subtreelinvel").data


def move(data: Any, speed: float) -> float:
    vx = com_velocity(data)[0]
    m = tolerance(vx, bounds=(speed, float("inf")), margin=speed, value_at_margin=0, sigmoid="linear")
    return float((5 * m + 1) / 6)


def dont_move(data: Any) -> float:
    return float(tolerance(com_velocity(data)[:2], margin=2).mean())


def locomotion(speed: float) -> Callable[[Any], tuple[float, Terms]]:
    def reward(data: Any) -> tuple[float, Terms]:
        terms = {"small_control": small_control(data), "standing": standing(data), "upright": upright(data)}
        terms["move" if speed > 0 else "dont_move"] = move(data, speed) if speed > 0 else dont_move(data)
        return float(np.prod(list(terms.values()))), terms

    return reward


def pelvis_below(height: float) -> Callable[[Any], bool]:
    return lambda data: bool(data.qpos[2] < height)


def floor(spec: mujoco.MjSpec) -> None:
    spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.0, 0.0, 0.05], rgba=[0.5, 0.55, 0.6, 1]
    )
    spec.worldbody.add_light(pos=[0.0, 0.0, 4.0], dir=[0.0, 0.0, -1.0], diffuse=[0.8, 0.8, 0.8])


@dataclass(frozen=True)
class Task:
    name: str
    reward: Callable[[Any], tuple[float, Terms]]
    terminated: Callable[[Any], bool]
    scene: Callable[[mujoco.MjSpec], None]
    success_bar: float
    terms: tuple[str, ...]  # the reward's factors, as info reports them


TASKS: dict[str, Task] = {
    "stand": Task(
        "stand", locomotion(0.0), pelvis_below(0.2), floor, 800.0, ("small_control", "standing", "upright", "dont_move")
    ),
    "walk": Task(
        "walk",
        locomotion(WALK_SPEED),
        pelvis_below(0.2),
        floor,
        700.0,
        ("small_control", "standing", "upright", "move"),
    ),
    "run": Task(
        "run", locomotion(RUN_SPEED), pelvis_below(0.2), floor, 700.0, ("small_control", "standing", "upright", "move")
    ),
}
