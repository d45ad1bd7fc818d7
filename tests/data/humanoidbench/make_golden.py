"""Regenerates golden_<robot>.json from the official HumanoidBench (carlosferrazza/humanoid-bench,
commit 791405f), for test_humanoidbench_golden.py. Run it in a venv that has the official package
and MuJoCo 4.0.1 (see docs/humanoidbench.md, "Checked against the official suite"):

    /work/venvs/hb-official/bin/python tests/data/humanoidbench/make_golden.py

For each task it records, from the official environment:
- states: qpos, qvel and ctrl of the robot's body joints (wrist yaw included) and of the props,
  with the hands' joints at 0 and their servos at rest (zero force), and the official reward, its
  terms and the termination there. Reached by short seeded random rollouts from the keyframe, plus
  three built from one of them (moving, fallen, placed into an obstacle), then rounded to 6
  decimals before the official code evaluates them. With hands, the robot's
  velocity is a pure translation (the centre of mass then moves with it whatever the hands
  weigh); without, the full qvel is kept.
- rollouts from the exact keyframe (no reset noise) for up to HORIZON steps: one holding the
  keyframe pose, one with a fixed action sequence drawn from a seed: the return and the step
  that terminated (or null).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import gymnasium as gym
import humanoid_bench  # noqa: F401  (registers the ids)
import mujoco
import numpy as np

TASKS = (
    "stand", "walk", "run", "crawl", "stair", "hurdle", "pole",
    "balance_simple", "balance_hard", "sit_simple", "sit_hard",
)  # fmt: skip
HORIZON = 120
STATE_STEPS = (0, 8, 25)  # random steps from the keyframe before each recorded state
MOVING = (0.3, -0.2, 0.05)  # root velocity of the moving state: under the pole task's 0.5 m/s
FALLEN_Z = 0.15  # pelvis height of the fallen state
PLACED = {"pole": (1.0, 0.75), "hurdle": (3.0, 4.5)}  # the torso inside a pole, a barrier
ACTION_SEED, ACTION_SCALE = 0, 0.1  # the fixed sequence: held pose + uniform(-scale, scale)
# official reward-term names -> flatwm's (terms flatwm has no counterpart of are left out)
TERMS = {
    "small_control": "small_control",
    "standing": "standing",
    "upright": "upright",
    "move": "move",
    "dont_move": "dont_move",
    "crawling": "crawling",
    "crawling_head": "crawling_head",
    "in_tunnel": "in_tunnel",
    "wall_collision_discount": "wall_discount",
    "collision_discount": "pole_discount",
    "sitting": "sitting",
    "sitting_posture": "posture",
}


def name(m: mujoco.MjModel, kind: mujoco.mjtObj, i: int) -> str:
    return mujoco.mj_id2name(m, kind, i) or ""


def layout(m: mujoco.MjModel) -> tuple[list[str], list[str]]:
    """The recorded joints (root, body joints, wrist yaw, props' free joints named by body) and
    the recorded actuators (every actuator not of a hand)."""
    joints = []
    for j in range(m.njnt):
        n = name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
        if n.startswith(("lh_", "rh_")):
            continue
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            n = "root" if j == 0 else "prop:" + name(m, mujoco.mjtObj.mjOBJ_BODY, m.jnt_bodyid[j])
        joints.append(n)
    actuators = [name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(m.nu)]
    return joints, [a for a in actuators if not a.startswith(("lh_", "rh_"))]


def joint_id(m: mujoco.MjModel, n: str) -> int:
    if n == "root":
        return 0
    if n.startswith("prop:"):
        return int(m.body_jntadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n[5:])])
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)


def widths(m: mujoco.MjModel, j: int) -> tuple[int, int]:
    free = m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
    return (7, 6) if free else (1, 1)


def held_action(env: object) -> np.ndarray:
    """The normalised action whose servo targets are the keyframe's joint angles (hands: 0)."""
    m, u = env.model, env.unwrapped
    key = m.key_qpos[0]
    target = np.array(
        [key[m.jnt_qposadr[m.actuator_trnid[i, 0]]] if m.actuator_trntype[i] == 0 else 0.0 for i in range(m.nu)]
    )
    return np.clip(2 * (target - u.action_low) / (u.action_high - u.action_low) - 1, -1, 1)


def set_state(env: object, qpos: np.ndarray, qvel: np.ndarray) -> None:
    env.set_state(qpos, qvel)  # gymnasium's: writes qpos and qvel, then mj_forward


def evaluate(env: object) -> tuple[float, dict[str, float], bool]:
    reward, info = env.task.get_reward()
    terminated, _ = env.task.get_terminated()
    terms = {TERMS[k]: float(v) for k, v in info.items() if k in TERMS}
    return float(reward), terms, bool(terminated)


def record_states(env: object, robot: str, task: str, joints: list[str], actuators: list[str], seed: int) -> list[dict]:
    m, d = env.model, env.data
    rng = np.random.default_rng(seed)
    held = held_action(env)
    states, reached = [], []
    for steps in STATE_STEPS:
        env.reset(seed=seed)
        set_state(env, m.key_qpos[0].copy(), np.zeros(m.nv))
        for _ in range(steps):
            env.step(np.clip(held + rng.uniform(-0.4, 0.4, m.nu), -1, 1))
        reached.append((d.qpos.copy(), d.qvel.copy(), d.ctrl.copy()))
    # constructed from the second: moving forward and sideways; fallen; placed into an obstacle
    qpos, qvel, ctrl = reached[1]
    moving = qvel.copy()
    moving[:3] = MOVING
    fallen = qpos.copy()
    fallen[2] = FALLEN_Z
    reached += [(qpos, moving, ctrl), (fallen, qvel, ctrl)]
    if task in PLACED:
        placed = qpos.copy()
        placed[:2] = PLACED[task]
        reached.append((placed, qvel, ctrl))
    for qpos, qvel, ctrl in reached:
        qpos, qvel = qpos.copy(), qvel.copy()
        for j in range(m.njnt):  # the hands' joints at 0
            if name(m, mujoco.mjtObj.mjOBJ_JOINT, j).startswith(("lh_", "rh_")):
                qpos[m.jnt_qposadr[j]] = 0.0
        if robot == "h1hand":  # a pure translation of the whole model
            v = qvel[:3].copy()
            qvel[:] = 0.0
            qvel[:3] = v
        qpos, qvel = np.round(qpos, 6), np.round(qvel, 6)
        for j in range(m.njnt):  # free joints' quaternions unit again after rounding
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                a = m.jnt_qposadr[j] + 3
                qpos[a : a + 4] /= np.linalg.norm(qpos[a : a + 4])
        ctrl = np.round(ctrl, 6)
        set_state(env, qpos, qvel)
        hands = [i for i in range(m.nu) if name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i).startswith(("lh_", "rh_"))]
        ctrl[hands] = d.actuator_length[hands]  # hands' servos at rest
        d.ctrl[:] = ctrl
        mujoco.mj_forward(m, d)
        assert np.abs(d.actuator_force[hands]).max(initial=0.0) < 1e-9
        reward, terms, terminated = evaluate(env)
        flat_q, flat_v = [], []
        for n in joints:
            j = joint_id(m, n)
            nq, nv = widths(m, j)
            flat_q += qpos[m.jnt_qposadr[j] : m.jnt_qposadr[j] + nq].tolist()
            flat_v += qvel[m.jnt_dofadr[j] : m.jnt_dofadr[j] + nv].tolist()
        acts = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in actuators]
        states.append(
            {
                "qpos": flat_q,
                "qvel": flat_v,
                "ctrl": ctrl[acts].tolist(),
                "reward": round(reward, 12),
                "terms": {k: round(v, 12) for k, v in terms.items()},
                "terminated": terminated,
            }
        )
    return states


def rollout(env: object, actions: np.ndarray) -> dict:
    m = env.model
    env.reset(seed=0)
    set_state(env, m.key_qpos[0].copy(), np.zeros(m.nv))
    total, end = 0.0, None
    for t, a in enumerate(actions):
        _, reward, terminated, _, _ = env.step(a)
        total += float(reward)
        if terminated:
            end = t + 1
            break
    return {"return": total, "terminated_at": end}


def fixed_actions(held: np.ndarray, body: list[int]) -> np.ndarray:
    """HORIZON steps: the held pose, with uniform noise on the body's servos (hands held)."""
    rng = np.random.default_rng(ACTION_SEED)
    noise = rng.uniform(-ACTION_SCALE, ACTION_SCALE, (HORIZON, len(body)))
    actions = np.tile(held, (HORIZON, 1))
    actions[:, body] = np.clip(actions[:, body] + noise, -1, 1)
    return actions


def main(out: Path) -> None:
    for robot in ("h1", "h1hand"):
        golden: dict = {"commit": "791405f", "mujoco": mujoco.__version__, "horizon": HORIZON,
                        "action_seed": ACTION_SEED, "action_scale": ACTION_SCALE, "tasks": {}}  # fmt: skip
        for i, task in enumerate(TASKS):
            np.random.seed(i)  # sit_hard's reset draws from numpy's global generator
            env = gym.make(f"{robot}-{task}-v0", render_mode=None).unwrapped
            joints, actuators = layout(env.model)
            held = held_action(env)
            body = [mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in actuators]
            golden["tasks"][task] = {
                "joints": joints,
                "actuators": actuators,
                "states": record_states(env, robot, task, joints, actuators, seed=i),
                "held": rollout(env, np.tile(held, (HORIZON, 1))),
                "fixed": rollout(env, fixed_actions(held, body)),
            }
            env.close()
            print(robot, task, golden["tasks"][task]["held"], golden["tasks"][task]["fixed"], flush=True)
        (out / f"golden_{robot}.json").write_text(json.dumps(golden, separators=(",", ":")) + "\n")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent)
