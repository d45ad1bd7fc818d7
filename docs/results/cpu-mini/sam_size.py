"""SAM's size at its radius in cpu-mini's setting: ||grad L(w + e) - grad L(w)|| / ||grad L(w)||,
e = rho grad L / ||grad L||, for TD-MPC2's consistency loss w.r.t. the dynamics at initialisation
(model size 1), on one batch of 256 windows of two random-action episodes per task and seed.

    PYTHONPATH=src python docs/results/cpu-mini/sam_size.py   # about a minute on one core
"""

import tempfile
from pathlib import Path

import numpy as np

from flatwm.agents.tdmpc2 import TDMPC2Config
from flatwm.buffers import EpisodeBuffer
from flatwm.config import build
from flatwm.diagnostics._params import displaced, gradient, norm, param_list
from flatwm.diagnostics.splits import collect_common
from flatwm.train.run import setup

with tempfile.TemporaryDirectory() as tmp:
    for task in ("dmc/cartpole-swingup", "dmc/reacher-easy"):
        for seed in (1, 2, 3):
            cfg = build(TDMPC2Config, {"task": task, "model_size": 1, "seed": seed, "device": "cpu", "threads": 1})
            env, agent, _ = setup(cfg)
            env.close()
            data = collect_common(task, Path(tmp) / f"{seed}.pt", 2, seed)
            buffer = EpisodeBuffer(10**6, cfg.horizon, cfg.batch_size)
            for episode in data["episodes"]:
                buffer.add(episode)
            loss_fn, params, _ = agent.dynamics_loss(buffer.sample(np.random.default_rng(seed)))
            ps = param_list(params)
            _, g = gradient(loss_fn, ps)
            for rho in (2.5e-5, 1e-3, 5e-2):
                with displaced(ps, [gi * (rho / norm(g)) for gi in g]):
                    _, moved = gradient(loss_fn, ps)
                change = norm([a - b for a, b in zip(moved, g)]) / norm(g)
                print(f"{task} seed {seed} rho {rho:g}: relative change of the gradient {change:.3g}")
