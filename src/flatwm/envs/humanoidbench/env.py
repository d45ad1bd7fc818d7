"""A HumanoidBench task as a flatwm environment: HumanoidBench's control step of 0.02 s (10
physics steps of 0.002 s), 1000 steps per episode, a reset to the standing keyframe with uniform
+-0.01 noise on qpos, actions in [-1, 1] mapped linearly onto the servos' control ranges, and the
full qpos and qvel as the observation. ``info`` carries each reward term and ``success`` (the
episode's return so far has reached the task's success bar)."""

from __future__ import annotations

import warnings
from typing import Any

import mujoco
import numpy as np
import torch
from torch import Tensor

from flatwm.envs.humanoidbench import robot
from flatwm.envs.humanoidbench.tasks import TASKS

ROBOTS = {"h1hand": True, "h1": False}  # name -> with hands
FRAME_SKIP = 10
TIMESTEP = 0.002
EPISODE_STEPS = 1000
NOISE = 0.01
# H1's standing keyframe (HumanoidBench's qpos0): hips pitched -0.4, knees 0.8, ankles -0.4, all else 0
KEYFRAME = {
    f"{side}_{joint}": value
    for side in ("left", "right")
    for joint, value in (("hip_pitch", -0.4), ("knee", 0.8), ("ankle", -0.4))
}


def compile_model(robot_name: str, task: str) -> mujoco.MjModel:
    spec = robot.build(hands=ROBOTS[robot_name])
    TASKS[task].scene(spec)
    spec.option.timestep = TIMESTEP
    with warnings.catch_warnings():  # the hands' own compiler settings lose to H1's: expected
        warnings.simplefilter("ignore", UserWarning)
        return spec.compile()


# the official suite's action layout: the H1's joints in this order (the wrists where the robot has
# them), then the left hand and the right, each as wrist, thumb, first, middle, ring, little finger
# (proximal to distal within a finger)
OFFICIAL_BODY_ORDER = (
    "left_hip_yaw", "left_hip_roll", "left_hip_pitch", "left_knee", "left_ankle",
    "right_hip_yaw", "right_hip_roll", "right_hip_pitch", "right_knee", "right_ankle",
    "torso",
    "left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw", "left_elbow", "left_wrist_yaw",
    "right_shoulder_pitch", "right_shoulder_roll", "right_shoulder_yaw", "right_elbow", "right_wrist_yaw",
)  # fmt: skip
OFFICIAL_FINGER_ORDER = ("WR", "TH", "FF", "MF", "RF", "LF")


def official_action_order(names: list[str]) -> list[int]:
    """For each position of the official action vector, the index of the model's actuator it drives."""
    order = [n for n in OFFICIAL_BODY_ORDER if n in names]
    for side in ("lh_", "rh_"):
        hand = [n for n in names if n.startswith(side)]
        for finger in OFFICIAL_FINGER_ORDER:
            order += [n for n in hand if f":A_{finger}J" in n]
    if sorted(order) != sorted(names):
        raise ValueError(f"actuators outside the official layout: {sorted(set(names) - set(order))}")
    return [names.index(n) for n in order]


# what an action vector means and what it drives, by version: a checkpoint records the one it was
# written with, and one of another version is refused (train.checkpoint.check_env_layout)
LAYOUTS = {
    1: "flatwm before 0.3: its own actuator order (right hand first, the thumb last in a hand) and "
    "gymnasium-robotics' hand values",
    2: "the official suite's actuator order, the official hands (masses, inertias, joints, servos, collision "
    "geoms) and the official feet",
}


class HumanoidBenchEnv:
    episodic = True
    render_fps = 1.0 / (FRAME_SKIP * TIMESTEP)  # one frame per control step
    layout_version = 2
    layouts = LAYOUTS

    def __init__(self, robot_name: str, task: str, seed: int) -> None:
        if robot_name not in ROBOTS:
            raise ValueError(
                f"unknown robot {robot_name!r} in humanoidbench/{robot_name}-{task}; robots: {sorted(ROBOTS)}"
            )
        if task not in TASKS:
            raise ValueError(f"unknown HumanoidBench task {task!r}; tasks: {sorted(TASKS)}")
        self.name = f"humanoidbench/{robot_name}-{task}"
        self.task = TASKS[task]
        self.model = compile_model(robot_name, task)
        self.data = mujoco.MjData(self.model)
        self.obs_dim = self.model.nq + self.model.nv
        self.action_dim = self.model.nu
        self.max_episode_steps = EPISODE_STEPS
        self._low, self._high = self.model.actuator_ctrlrange[:, 0].copy(), self.model.actuator_ctrlrange[:, 1].copy()
        names = [mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(self.model.nu)]
        # actions come in the official suite's order, so that its policies and wrappers index them as there
        self.action_order = np.array(official_action_order(names))
        # props' free joints start where their bodies are placed; the robot at the task's keyframe
        self.qpos0 = self.model.qpos0.copy()
        self.qpos0[:7] = [*self.task.root, 1.0, 0.0, 0.0, 0.0]
        for joint, value in KEYFRAME.items():
            self.qpos0[self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, joint)]] = value
        self._rng = np.random.default_rng(seed)
        self._t, self._return = 0, 0.0
        self._renderer: mujoco.Renderer | None = None

    def _obs(self) -> Tensor:
        return torch.from_numpy(np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float32))

    def reset(self) -> Tensor:
        mujoco.mj_resetData(self.model, self.data)
        qpos = self.qpos0 + self._rng.uniform(-NOISE, NOISE, self.model.nq)
        if self.task.randomise is not None:
            self.task.randomise(qpos, self._rng)
        # the root's quaternion keeps its noise unnormalised, as the official reset leaves it
        # (MuJoCo normalises it where it reads it)
        self.data.qpos[:] = qpos
        mujoco.mj_forward(self.model, self.data)
        self._t, self._return = 0, 0.0
        return self._obs()

    def step(self, action: Tensor) -> tuple[Tensor, float, bool, dict[str, float]]:
        given = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
        if given.shape != (self.action_dim,):
            raise ValueError(f"{self.name} takes actions of {self.action_dim} values, got {given.shape[0]}")
        a = np.empty_like(given)
        a[self.action_order] = given  # the official layout onto the model's actuators
        self.data.ctrl[:] = self._low + (a + 1) * 0.5 * (self._high - self._low)
        mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP)
        reward, terms = self.task.reward(self.data)
        terminated = self.task.terminated(self.data)
        self._t += 1
        self._return += reward
        info = {**terms, "terminated": float(terminated), "success": float(self._return >= self.task.success_bar)}
        return self._obs(), reward, terminated or self._t >= self.max_episode_steps, info

    def render(self, width: int = 320, height: int = 240) -> np.ndarray:
        """An RGB frame (height, width, 3) from a camera that follows the pelvis (MUJOCO_GL=egl
        renders without a display, in software where there is no GPU)."""
        if self._renderer is None or self._renderer.width != width or self._renderer.height != height:
            self._renderer = mujoco.Renderer(self.model, height=height, width=width)
        camera = mujoco.MjvCamera()
        camera.lookat[:] = self.data.body("pelvis").xpos
        camera.distance, camera.elevation, camera.azimuth = 3.5, -15.0, 150.0
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    def describe(self) -> dict[str, Any]:
        m = self.model
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, int(i)) for i in self.action_order]
        return {
            "task": self.name,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "nq": m.nq,
            "nv": m.nv,
            "actuators": names,
            "reward_terms": self.task.terms,
            "success_bar": self.task.success_bar,
        }

    def rng_state(self) -> Any:
        return self._rng.bit_generator.state

    def set_rng_state(self, state: Any) -> None:
        self._rng.bit_generator.state = state

    def snapshot(self) -> dict[str, Any]:
        """Everything the rest of the episode depends on (a checkpoint taken mid-episode): the
        simulation, the reset generator, the step count and the return so far (success reads it)."""
        from flatwm.envs import mujoco_state

        return {
            "mujoco": mujoco_state.snapshot(self.model, self.data),
            "rng": self._rng.bit_generator.state,
            "t": self._t,
            "return": self._return,
        }

    def restore(self, saved: dict[str, Any]) -> None:
        from flatwm.envs import mujoco_state

        mujoco_state.restore(self.model, self.data, saved["mujoco"])
        self._rng.bit_generator.state = saved["rng"]
        self._t, self._return = saved["t"], saved["return"]

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
