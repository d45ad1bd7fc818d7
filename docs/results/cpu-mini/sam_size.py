"""SAM's size at its radius in cpu-mini's setting: ||grad L(w + e) - grad L(w)|| / ||grad L(w)||,
e = rho grad L / ||grad L||, for TD-MPC2's consistency loss w.r.t. the dynamics (model size 1),
on one batch of 256 windows.

    PYTHONPATH=src python docs/results/cpu-mini/sam_size.py            # at initialisation, ~1 min
    PYTHONPATH=src python docs/results/cpu-mini/sam_size.py RUN_DIR... # at a run's end

At initialisation: each task and seed, a batch from two random-action episodes. At a run's end
(the run directory must hold its checkpoint): the trained weights, a batch from the run's own
replay drawn with the run's seed.
"""

import sys
import tempfile
from pathlib import Path

import numpy as np

from flatwm.agents.tdmpc2 import TDMPC2Config
from flatwm.buffers import EpisodeBuffer
from flatwm.config import build, from_dict
from flatwm.diagnostics._params import displaced, gradient, norm, param_list
from flatwm.diagnostics.splits import collect_common
from flatwm.train import checkpoint
from flatwm.train.run import setup

RADII = (2.5e-5, 1e-3, 5e-2)


def changes(agent, buffer: EpisodeBuffer, seed: int) -> list[float]:
    loss_fn, params, _ = agent.dynamics_loss(buffer.sample(np.random.default_rng(seed)))
    ps = param_list(params)
    _, g = gradient(loss_fn, ps)
    out = []
    for rho in RADII:
        with displaced(ps, [gi * (rho / norm(g)) for gi in g]):
            _, moved = gradient(loss_fn, ps)
        out.append(norm([a - b for a, b in zip(moved, g)]) / norm(g))
    return out


def buffer_of(episodes, cfg: TDMPC2Config) -> EpisodeBuffer:
    buffer = EpisodeBuffer(10**6, cfg.horizon, cfg.batch_size)
    for episode in episodes:
        buffer.add(episode)
    return buffer


def show(what: str, values: list[float]) -> None:
    print(what + ", relative change of the gradient: " + ", ".join(f"{v:.3g} at {r:g}" for r, v in zip(RADII, values)))


if len(sys.argv) > 1:
    for run_dir in map(Path, sys.argv[1:]):
        state = checkpoint.load(run_dir / checkpoint.CHECKPOINT)
        cfg = from_dict(TDMPC2Config, {**state["config"], "device": "cpu", "threads": 1})
        env, agent, _ = setup(cfg)
        env.close()
        agent.load_state_dict(state["agent"])
        show(
            f"{run_dir} (sam.rho={cfg.sam.rho:g})",
            changes(agent, buffer_of(state["buffer"]["episodes"], cfg), cfg.seed),
        )
else:
    with tempfile.TemporaryDirectory() as tmp:
        for task in ("dmc/cartpole-swingup", "dmc/reacher-easy"):
            for seed in (1, 2, 3):
                cfg = build(TDMPC2Config, {"task": task, "model_size": 1, "seed": seed, "device": "cpu", "threads": 1})
                env, agent, _ = setup(cfg)
                env.close()
                data = collect_common(task, Path(tmp) / f"{task.replace('/', '-')}-{seed}.pt", 2, seed)
                show(f"{task} seed {seed}", changes(agent, buffer_of(data["episodes"], cfg), seed))
