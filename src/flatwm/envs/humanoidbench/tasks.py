"""HumanoidBench's tasks: reward terms, terminations, scenes and success bars, written from the
task definitions of carlosferrazza/humanoid-bench (``envs/basic_locomotion_envs.py``).

Shared terms (``tol`` is dm_control's ``rewards.tolerance``):
small_control = (4 + mean tol(actuator force, margin 10, quadratic)) / 5;
standing = tol(head z, (1.65, inf), margin 0.4125) (on the balance board the bound is 0.37 m higher,
the margin the same); upright = tol(torso zz, (0.9, inf), linear,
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
POLE_SPEED = 0.5  # HumanoidBench's pole task moves at half the walking speed

Terms = dict[str, float]


def small_control(data: Any) -> float:
    return float((4 + tolerance(data.actuator_force, margin=10, value_at_margin=0, sigmoid="quadratic").mean()) / 5)


def standing(data: Any, height: float = STAND_HEIGHT) -> float:
    return float(tolerance(data.site("head").xpos[2], bounds=(height, float("inf")), margin=STAND_HEIGHT / 4))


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


def touching(data: Any, prefix: str) -> bool:
    """Whether any contact involves a geom whose name starts with ``prefix``."""
    model = data.model
    for c in data.contact[: data.ncon]:
        for g in (c.geom1, c.geom2):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g))
            if name and name.startswith(prefix):
                return True
    return False


def crawl_reward(data: Any) -> tuple[float, Terms]:
    low, high = 0.6, 1.0  # HumanoidBench's crawl height 0.8 +- 0.2
    pelvis_quat = data.body("pelvis").xquat
    terms = {
        "small_control": small_control(data),
        "crawling": float(tolerance(data.site("imu").xpos[2], bounds=(low, high), margin=1)),
        "crawling_head": float(tolerance(data.site("head").xpos[2], bounds=(low, high), margin=1)),
        "move": move(data, WALK_SPEED),
        "orientation": float(tolerance(np.linalg.norm(pelvis_quat - np.array([0.75, 0, 0.65, 0])), margin=1)),
        "in_tunnel": float(tolerance(data.site("imu").xpos[1], bounds=(-1, 1), margin=0)),
    }
    shaped = 0.1 * terms["small_control"] + 0.25 * min(terms["crawling"], terms["crawling_head"])
    shaped += 0.4 * terms["move"] + 0.25 * terms["orientation"]
    return shaped * terms["in_tunnel"], terms


def stair_reward(data: Any) -> tuple[float, Terms]:
    head = data.site("head").xpos[2]
    clear = [
        tolerance(head - data.site(f"{side}_foot").xpos[2], bounds=(1.2, float("inf")), margin=0.45)
        for side in ("left", "right")
    ]
    terms = {"small_control": small_control(data), "standing": float(np.prod(clear)), "upright": upright(data, 0.5)}
    terms["move"] = move(data, WALK_SPEED)
    return float(np.prod(list(terms.values()))), terms


def hurdle_reward(data: Any) -> tuple[float, Terms]:
    terms = {"small_control": small_control(data), "standing": standing(data), "upright": upright(data, 0.8)}
    terms["move"] = move(data, RUN_SPEED)
    terms["wall_discount"] = 0.1 if touching(data, "barrier") else 1.0
    return float(np.prod(list(terms.values()))), terms


def pole_reward(data: Any) -> tuple[float, Terms]:
    terms = {"small_control": small_control(data), "standing": standing(data), "upright": upright(data)}
    terms["move"] = move(data, POLE_SPEED)
    terms["pole_discount"] = 0.1 if touching(data, "pole") else 1.0
    stand = terms["small_control"] * terms["standing"] * terms["upright"]
    return (0.5 * stand + 0.5 * terms["move"]) * terms["pole_discount"], terms


def torso_tilted(data: Any) -> bool:
    return bool(data.body("torso_link").xmat[8] < 0.1)


def never(data: Any) -> bool:
    return False


def _box(body: Any, name: str, pos: list[float], size: list[float]) -> None:
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=size, rgba=[0.45, 0.45, 0.5, 1])


def tunnel(spec: mujoco.MjSpec) -> None:
    """Walls and a ceiling from x = 2.2 to 18.2 m, the ceiling's underside at 1.15 m."""
    floor(spec)
    body = spec.worldbody.add_body(name="tunnel", pos=[2.2, 0, 0])
    _box(body, "tunnel_left_wall", [8, -1.35, 0.775], [8, 0.2, 0.775])
    _box(body, "tunnel_right_wall", [8, 1.35, 0.775], [8, 0.2, 0.775])
    _box(body, "tunnel_ceiling", [8, 0, 1.35], [8, 1.15, 0.2])


def stairs(spec: mujoco.MjSpec) -> None:
    """Four flights up and down of five 0.18 m steps, 0.6 m deep, centred at x = 3.2, 9.2, 15.2
    and 21.2 m, between side walls (y = +-5.05) and with a back wall at x = -2.1."""
    floor(spec)
    body = spec.worldbody.add_body(name="stairs", pos=[0.2, 0, 0])
    for i, x in enumerate((3.0, 9.0, 15.0, 21.0)):
        for k, half in enumerate((2.7, 2.1, 1.5, 0.9, 0.3)):
            _box(body, f"stair_{i}_{k}", [x, 0, 0.09 + 0.18 * k], [half, 5.0, 0.09])
    # the walls stand where HumanoidBench puts them, not shifted with the flights
    _box(spec.worldbody, "stairs_left_wall", [13.5, -5.05, 2], [15.5, 0.1, 2])
    _box(spec.worldbody, "stairs_right_wall", [13.5, 5.05, 2], [15.5, 0.1, 2])
    _box(spec.worldbody, "stairs_back_wall", [-2.1, 0, 2], [0.1, 7.25, 2])


def hurdles(spec: mujoco.MjSpec) -> None:
    """Ten hurdles 0.375 m high every 7 m from x = 7 to 70 m, between barriers (touching a
    barrier discounts the reward, as HumanoidBench's code does)."""
    floor(spec)
    for i, x in enumerate(range(7, 71, 7)):
        _box(spec.worldbody, f"hurdle_{i}", [x, 0, 0.1875], [0.03, 5, 0.1875])
    _box(spec.worldbody, "barrier_left", [35.0, -4.725, 1], [35.5, 0.275, 1])
    _box(spec.worldbody, "barrier_right", [35.0, 4.725, 1], [35.5, 0.275, 1])
    _box(spec.worldbody, "barrier_behind", [-0.525, 0, 1], [0.05, 5, 1])


def poles(spec: mujoco.MjSpec) -> None:
    """41 rows of 2 m poles (radius 0.05) from x = 1 to 41 m: four in odd rows, three in even
    rows, between barriers at y = +-3.15 and behind x = -0.6 (touching those costs nothing)."""
    floor(spec)
    _box(spec.worldbody, "side_left", [20.0, -3.15, 1], [20.75, 0.15, 1])
    _box(spec.worldbody, "side_right", [20.0, 3.15, 1], [20.75, 0.15, 1])
    _box(spec.worldbody, "side_behind", [-0.6, 0, 1], [0.15, 3, 1])
    for row in range(1, 42):
        ys = (2.25, 0.75, -0.75, -2.25) if row % 2 else (1.5, 0.0, -1.5)
        for c, y in enumerate(ys):
            spec.worldbody.add_geom(
                name=f"pole_r{row}_c{c + 1}",
                type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                pos=[float(row), y, 1.0],
                size=[0.05, 1.0, 0.0],
                rgba=[0.6, 0.4, 0.2, 1],
            )


@dataclass(frozen=True)
class Task:
    name: str
    reward: Callable[[Any], tuple[float, Terms]]
    terminated: Callable[[Any], bool]
    scene: Callable[[mujoco.MjSpec], None]
    success_bar: float
    terms: tuple[str, ...]  # the reward's factors, as info reports them
    root: tuple[float, float, float] = (0.0, 0.0, 0.98)  # the keyframe's pelvis position
    randomise: Callable[[np.ndarray, np.random.Generator], None] | None = None  # on qpos at reset


def balance_reward(data: Any) -> tuple[float, Terms]:
    terms = {
        "small_control": small_control(data),
        "standing": standing(data, STAND_HEIGHT + 0.37),  # on the board: head 0.37 m higher
        "upright": upright(data),
        "dont_move": dont_move(data),
    }
    return float(np.prod(list(terms.values()))), terms


def balance_terminated(data: Any) -> bool:
    """The pelvis below 0.8 m, the sphere touching anything but the floor or the board, or the
    floor touching anything but the sphere."""
    if data.qpos[2] < 0.8:
        return True
    m = data.model
    floor_id, sphere, board = (
        mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("floor", "pivot_sphere", "board")
    )
    for c in data.contact[: data.ncon]:
        pair = {int(c.geom1), int(c.geom2)}
        if sphere in pair and not pair & {floor_id, board}:
            return True
        if floor_id in pair and sphere not in pair:
            return True
    return False


def balance_scene(free_sphere: bool) -> Callable[[mujoco.MjSpec], None]:
    def scene(spec: mujoco.MjSpec) -> None:
        """A 0.3 x 1.1 m board, free, on a sphere of radius 0.17 (fixed, or free for the hard task)."""
        floor(spec)
        board = spec.worldbody.add_body(name="board_body", pos=[0, 0, 0.37])
        board.add_freejoint()
        _box(board, "board", [0, 0, 0], [0.15, 0.55, 0.03])
        pivot = spec.worldbody.add_body(name="pivot", pos=[0, 0, 0.17])
        if free_sphere:
            pivot.add_freejoint()
        pivot.add_geom(
            name="pivot_sphere", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.17, 0, 0], rgba=[0.3, 0.3, 0.3, 1]
        )

    return scene


def sit_reward(data: Any) -> tuple[float, Terms]:
    chair = data.body("chair").xpos
    head, imu = data.site("head").xpos[2], data.site("imu").xpos[2]
    terms = {
        "small_control": small_control(data),
        "sitting": float(tolerance(data.qpos[2], bounds=(0.68, 0.72), margin=0.2)),
        "on_chair": float(
            tolerance(data.qpos[0] - chair[0], bounds=(-0.19, 0.19), margin=0.2)
            * tolerance(data.qpos[1] - chair[1], margin=0.1)
        ),
        "upright": float(
            tolerance(
                data.body("torso_link").xmat[8],
                bounds=(0.95, float("inf")),
                sigmoid="linear",
                margin=0.9,
                value_at_margin=0,
            )
        ),
        "posture": float(tolerance(head - imu, bounds=(0.35, 0.45), margin=0.3)),
        "dont_move": dont_move(data),
    }
    sit = (0.5 * terms["sitting"] + 0.5 * terms["on_chair"]) * terms["upright"] * terms["posture"]
    return terms["small_control"] * sit * terms["dont_move"], terms


def chair_scene(free: bool) -> Callable[[mujoco.MjSpec], None]:
    def scene(spec: mujoco.MjSpec) -> None:
        """HumanoidBench's chair behind the robot (fixed, or free): its 15.7 kg are those of its
        wooden parts (legs, seat, backrest), which touch nothing; it collides through a 0.42 m
        block 0.475 m high and a backrest slab, which carry no mass."""
        floor(spec)
        chair = spec.worldbody.add_body(name="chair", pos=[-0.25, 0, 0])
        if free:
            chair.add_freejoint()
        wood = [
            *(([x, y, 0.225], [0.02, 0.02, 0.225]) for x in (0.19, -0.19) for y in (0.19, -0.19)),  # legs
            ([0, 0, 0.45], [0.21, 0.21, 0.025]),  # seat
            *(([-0.23, y, 0.6375], [0.02, 0.02, 0.2125]) for y in (0.19, -0.19)),  # backrest posts
            ([-0.23, 0, 0.77], [0.02, 0.21, 0.08]),  # backrest
        ]
        for i, (pos, size) in enumerate(wood):
            part = chair.add_geom(
                name=f"chair_wood_{i}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=size, rgba=[0.7, 0.55, 0.4, 1]
            )
            part.contype, part.conaffinity, part.density = 0, 0, 1000.0
        for name, pos, size in (
            ("chair_seat", [0, 0, 0.2375], [0.21, 0.21, 0.2375]),
            ("chair_back", [-0.23, 0, 0.65], [0.02, 0.21, 0.2]),
        ):
            block = chair.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=size, group=3)
            block.mass, block.density = 0.0, 0.0

    return scene


def randomise_start(qpos: np.ndarray, rng: np.random.Generator) -> None:
    """sit_hard: the robot starts at x in [0.2, 0.4], y in [-0.15, 0.15], turned by up to 1.8 rad."""
    qpos[0], qpos[1] = rng.uniform(0.2, 0.4), rng.uniform(-0.15, 0.15)
    yaw = rng.uniform(-1.8, 1.8)
    qpos[3:7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]


SIT_TERMS = ("small_control", "sitting", "on_chair", "upright", "posture", "dont_move")
BALANCE_TERMS = ("small_control", "standing", "upright", "dont_move")

LOCOMOTION_TERMS = ("small_control", "standing", "upright", "move")

TASKS: dict[str, Task] = {
    "stand": Task("stand", locomotion(0.0), pelvis_below(0.2), floor, 800.0, (*LOCOMOTION_TERMS[:3], "dont_move")),
    "walk": Task("walk", locomotion(WALK_SPEED), pelvis_below(0.2), floor, 700.0, LOCOMOTION_TERMS),
    "run": Task("run", locomotion(RUN_SPEED), pelvis_below(0.2), floor, 700.0, LOCOMOTION_TERMS),
    "crawl": Task(
        "crawl",
        crawl_reward,
        never,
        tunnel,
        700.0,
        ("small_control", "crawling", "crawling_head", "move", "orientation", "in_tunnel"),
    ),
    "stair": Task("stair", stair_reward, torso_tilted, stairs, 700.0, LOCOMOTION_TERMS),
    "hurdle": Task("hurdle", hurdle_reward, pelvis_below(0.2), hurdles, 700.0, (*LOCOMOTION_TERMS, "wall_discount")),
    "pole": Task("pole", pole_reward, pelvis_below(0.5), poles, 700.0, (*LOCOMOTION_TERMS, "pole_discount")),
    "balance_simple": Task(
        "balance_simple",
        balance_reward,
        balance_terminated,
        balance_scene(False),
        800.0,
        BALANCE_TERMS,
        (-0.1, 0.0, 1.38),
    ),
    "balance_hard": Task(
        "balance_hard", balance_reward, balance_terminated, balance_scene(True), 800.0, BALANCE_TERMS, (-0.1, 0.0, 1.38)
    ),
    "sit_simple": Task("sit_simple", sit_reward, pelvis_below(0.5), chair_scene(False), 750.0, SIT_TERMS),
    "sit_hard": Task(
        "sit_hard", sit_reward, pelvis_below(0.5), chair_scene(True), 750.0, SIT_TERMS, randomise=randomise_start
    ),
}
