"""Measures the hands of a compiled h1hand model, the official HumanoidBench's or flatwm's, into a
JSON of numbers (issue 32): per hand, its total mass, every body's mass, centre of mass and
principal inertia (in the elbow link's frame), every joint's range, axis (in that frame),
damping, armature and friction loss, every actuator's gain, bias, control and force range, and its
collision geoms (count, total volume by type) and contact pairs. Only what the simulator compiled
is read, so the two models are compared quantity by quantity whatever their files look like.

    # the official suite (see docs/humanoidbench.md, "Checked against the official suite"):
    /work/venvs/hb-official/bin/python tests/data/humanoidbench/measure_hands.py official > official_hands.json
    # flatwm's:
    .venv/bin/python tests/data/humanoidbench/measure_hands.py flatwm > flatwm_hands.json
    .venv/bin/python tests/data/humanoidbench/measure_hands.py compare official_hands.json flatwm_hands.json
"""

from __future__ import annotations

import json
import re
import sys
from typing import Any

import mujoco
import numpy as np

SIDES = {"left": "lh_", "right": "rh_"}
# with --hulls, each collision mesh's whole convex hull (what flatwm's data/official_hand.json holds)
FULL_HULLS = "--hulls" in sys.argv


def _name(m: mujoco.MjModel, kind: mujoco.mjtObj, i: int) -> str:
    return mujoco.mj_id2name(m, kind, i) or ""


def _short(n: str) -> str:
    """A hand element's name without its side prefix and the hand file's own prefix."""
    for p in ("lh_", "rh_"):
        n = n.removeprefix(p)
    return n.removeprefix("robot0:")


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, R.reshape(-1))
    return q


def official_model() -> mujoco.MjModel:
    import gymnasium as gym
    import humanoid_bench  # noqa: F401  (registers the ids)

    env = gym.make("h1hand-walk-v0")
    return env.unwrapped.model


def flatwm_model() -> mujoco.MjModel:
    from flatwm.envs.humanoidbench.robot import build

    return build(hands=True).compile()


def measure(m: mujoco.MjModel) -> dict[str, Any]:
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)  # at qpos0: every hand joint at 0
    out: dict[str, Any] = {}
    for side, prefix in SIDES.items():
        bodies = [b for b in range(m.nbody) if _name(m, mujoco.mjtObj.mjOBJ_BODY, b).startswith(prefix)]
        if not bodies:
            continue
        # positions and axes in the elbow link's frame: the hand files' own frames differ (the two
        # left hands are mirrored through different planes), the arm is the same
        elbow = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{side}_elbow_link")
        R0, p0 = d.xmat[elbow].reshape(3, 3), d.xpos[elbow]

        def local(v: np.ndarray) -> list[float]:
            return [round(float(x), 9) for x in R0.T @ (v - p0)]

        body_rows = {}
        for b in bodies:
            axes = np.zeros(4)
            mujoco.mju_mat2Quat(axes, (R0.T @ d.ximat[b].reshape(3, 3)).reshape(-1))
            body_rows[_short(_name(m, mujoco.mjtObj.mjOBJ_BODY, b))] = {
                "mass": round(float(m.body_mass[b]), 9),
                "com": local(d.xipos[b]),
                "inertia": sorted(round(float(x), 9) for x in m.body_inertia[b]),
                # the principal moments in the order of the principal axes, which ``iquat`` turns the
                # elbow link's frame into (what a model needs to take these values)
                "principal": [float(x) for x in m.body_inertia[b]],
                "iquat": [round(float(x), 9) for x in axes],
            }
        joints = {}
        for j in range(m.njnt):
            if m.jnt_bodyid[j] not in bodies:
                continue
            axis = R0.T @ d.xaxis[j]
            joints[_short(_name(m, mujoco.mjtObj.mjOBJ_JOINT, j))] = {
                "range": [round(float(x), 6) for x in m.jnt_range[j]],
                "axis": [round(float(x), 4) for x in axis],
                "damping": float(m.dof_damping[m.jnt_dofadr[j]]),
                "armature": float(m.dof_armature[m.jnt_dofadr[j]]),
                "frictionloss": float(m.dof_frictionloss[m.jnt_dofadr[j]]),
                "body": _short(_name(m, mujoco.mjtObj.mjOBJ_BODY, m.jnt_bodyid[j])),
            }
        actuators = {}
        for a in range(m.nu):
            n = _name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a)
            if not n.startswith(prefix):
                continue
            actuators[_short(n)] = {
                "tendon": bool(m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_TENDON),
                "gain": float(m.actuator_gainprm[a, 0]),
                "bias": [float(x) for x in m.actuator_biasprm[a, :3]],
                "ctrlrange": [round(float(x), 6) for x in m.actuator_ctrlrange[a]],
                "forcerange": [round(float(x), 6) for x in m.actuator_forcerange[a]],
            }
        geoms = [
            g for g in range(m.ngeom) if m.geom_bodyid[g] in bodies and (m.geom_contype[g] or m.geom_conaffinity[g])
        ]
        kinds: dict[str, int] = {}
        collision = []
        for g in geoms:
            k = mujoco.mjtGeom(m.geom_type[g]).name.removeprefix("mjGEOM_").lower()
            kinds[k] = kinds.get(k, 0) + 1
            row = {
                "body": _short(_name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])),
                "type": k,
                "size": [round(float(x), 9) for x in m.geom_size[g]],
                "pos": local(d.geom_xpos[g]),
                "quat": [round(float(x), 9) for x in _quat(R0.T @ d.geom_xmat[g].reshape(3, 3))],
                "contype": int(m.geom_contype[g]),
                "conaffinity": int(m.geom_conaffinity[g]),
                "condim": int(m.geom_condim[g]),
                "friction": [float(x) for x in m.geom_friction[g]],
                "solref": [float(x) for x in m.geom_solref[g]],
                "solimp": [float(x) for x in m.geom_solimp[g]],
                "margin": float(m.geom_margin[g]),
                "gap": float(m.geom_gap[g]),
            }
            if k == "mesh":  # the convex hull MuJoCo collides it through, in the geom's own frame
                from scipy.spatial import ConvexHull

                mesh = m.geom_dataid[g]
                verts = m.mesh_vert[m.mesh_vertadr[mesh] : m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
                hull = verts[ConvexHull(verts).vertices]
                row["hull_points"] = len(hull)
                # its extent in the elbow link's frame: a mesh's own frame is where the compiler put it
                R = R0.T @ d.geom_xmat[g].reshape(3, 3)
                placed = hull @ R.T + np.asarray(local(d.geom_xpos[g]))
                row["hull_bounds"] = [
                    [round(float(x), 6) for x in placed.min(0)],
                    [round(float(x), 6) for x in placed.max(0)],
                ]
                if FULL_HULLS:
                    row["hull"] = [[round(float(x), 7) for x in v] for v in hull]
            collision.append(row)
        out[side] = {
            "mass": round(float(sum(m.body_mass[b] for b in bodies)), 6),
            "bodies": body_rows,
            "joints": joints,
            "actuators": actuators,
            "collision_geoms": kinds,
            "collision": collision,
            "excludes": sorted(
                sorted(_short(_name(m, mujoco.mjtObj.mjOBJ_BODY, b)) for b in (int(sig >> 16), int(sig & 0xFFFF)))
                for sig in m.exclude_signature
                if int(sig >> 16) in bodies and int(sig & 0xFFFF) in bodies
            ),
        }
    return out


OPENAI_JOINT = re.compile(r"^(A_)?(WR|FF|MF|RF|LF|TH)J(\d)$")


def menagerie_names(hand: dict[str, Any]) -> dict[str, Any]:
    """gymnasium-robotics' (OpenAI's) joint and actuator names as MuJoCo Menagerie numbers them: one
    higher (OpenAI's WRJ1, FFJ3 are Menagerie's WRJ2, FFJ4); the actuator of a finger's coupled
    middle and distal joints, OpenAI's A_FFJ1 (on the middle joint, the distal one following it by
    a constraint), is Menagerie's A_FFJ0 (on the tendon of both)."""

    def rename(n: str) -> str:
        match = OPENAI_JOINT.match(n)
        if not match:
            return n
        a, finger, k = match.groups()
        coupled = a and finger in ("FF", "MF", "RF", "LF") and k == "1"
        return f"{a or ''}{finger}J{0 if coupled else int(k) + 1}"

    return {
        **hand,
        "joints": {rename(n): v for n, v in hand["joints"].items()},
        "actuators": {
            rename(n): {k: v for k, v in row.items() if k != "tendon"} for n, row in hand["actuators"].items()
        },
    }


def compare(a: dict[str, Any], b: dict[str, Any], tol: float = 1e-4) -> list[str]:
    """Every quantity of ``a`` (the official) that ``b`` (flatwm, OpenAI's names renamed) lacks or has otherwise."""
    b = {side: menagerie_names(hand) for side, hand in b.items()}
    lines = []
    for side in a:
        if side not in b:
            lines.append(f"{side}: no hand")
            continue
        x, y = a[side], b[side]
        lines.append(
            f"{side}: mass {x['mass']:.4f} vs {y['mass']:.4f} kg; collision geoms {x['collision_geoms']} vs {y['collision_geoms']}"
        )
        for kind in ("bodies", "joints", "actuators"):
            missing = sorted(set(x[kind]) - set(y[kind]))
            extra = sorted(set(y[kind]) - set(x[kind]))
            if missing or extra:
                lines.append(f"  {kind}: official only {missing}; flatwm only {extra}")
            for n in sorted(set(x[kind]) & set(y[kind])):
                for q, v in x[kind][n].items():
                    # what drives it is not a quantity (the names pair them); the principal axes are
                    # compared through the inertia and the centre of mass, their order being arbitrary
                    if q in ("tendon", "principal", "iquat"):
                        continue
                    w = y[kind][n].get(q)
                    same = v == w if isinstance(v, str) else w is not None and np.allclose(v, w, atol=tol)
                    if not same:
                        lines.append(f"  {kind} {n} {q}: {v} vs {w}")

        # the collision geoms, paired by body and kind in order of position; a mesh by its hull
        def key(r: dict[str, Any]) -> tuple:
            return (r["body"], r["type"], tuple(np.round(r["pos"], 4)))

        for g, h in zip(sorted(x["collision"], key=key), sorted(y["collision"], key=key)):
            quantities = ["contype", "conaffinity", "condim", "friction", "solref", "solimp", "margin", "gap"]
            # a mesh's frame is where the compiler centres it (the whole mesh's centre, or its hull's): its
            # hull's extent says where it is; the hull's point count depends on near-coplanar points
            quantities += ["hull_bounds"] if g["type"] == "mesh" else ["pos", "size"]
            if (g["body"], g["type"]) != (h["body"], h["type"]):
                lines.append(f"  collision: {g['body']} {g['type']} vs {h['body']} {h['type']}")
                continue
            for q in quantities:
                if not np.allclose(g[q], h[q], atol=tol):
                    lines.append(f"  collision {g['body']} {g['type']} {q}: {g[q]} vs {h[q]}")
            Rg, Rh = np.zeros(9), np.zeros(9)
            mujoco.mju_quat2Mat(Rg, np.asarray(g["quat"], float))
            mujoco.mju_quat2Mat(Rh, np.asarray(h["quat"], float))
            if g["type"] != "mesh" and not np.allclose(Rg, Rh, atol=tol):
                lines.append(f"  collision {g['body']} {g['type']} orientation: {g['quat']} vs {h['quat']}")
        if x["excludes"] != y["excludes"]:
            lines.append(f"  excludes: {x['excludes']} vs {y['excludes']}")
    return lines


def main() -> int:
    argv = [a for a in sys.argv[1:] if a != "--hulls"]
    which = argv[0] if argv else ""
    if which in ("official", "flatwm"):
        m = official_model() if which == "official" else flatwm_model()
        print(json.dumps(measure(m), indent=1))
        return 0
    if which == "compare" and len(argv) == 3:
        a, b = (json.loads(open(p).read()) for p in argv[1:3])
        print("\n".join(compare(a, b)))
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
