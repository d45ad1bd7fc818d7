"""Speed of the TD-MPC2 agent on CPU (or any device): time per update and per act().

Three agents from one initialisation — SAM off, ``sam.mode=term`` and ``sam.mode=full``, SAM on
the dynamics — are timed interleaved in one process (the machine is shared and noisy): medians
over ``repeats`` rounds after ``warmup`` rounds. Updates sample from a replay buffer filled with
random episodes of the task's shapes, as training would; act() plans with MPPI at the official
settings. Shapes come from the real environment when its suite is installed, else from the
built-in table (dog-run: obs 223, action 38; cartpole-swingup: obs 5, action 1).
"""

from __future__ import annotations

import copy
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

import flatwm
from flatwm.agents.tdmpc2 import TDMPC2Agent, TDMPC2Config
from flatwm.buffers import EpisodeBuffer
from flatwm.config import build

SHAPES = {"dmc/dog-run": (223, 38), "dmc/cartpole-swingup": (5, 1)}
EPISODE = 500


def _shapes(task: str) -> tuple[int, int]:
    try:
        from flatwm.envs import make

        env = make(task, 0)
        dims = env.obs_dim, env.action_dim
        env.close()
        return dims
    except ImportError:
        if task not in SHAPES:
            raise
        return SHAPES[task]


def _filled_buffer(obs_dim: int, act_dim: int, cfg: TDMPC2Config, episodes: int = 4) -> EpisodeBuffer:
    g = torch.Generator().manual_seed(0)
    buf = EpisodeBuffer(10 * (EPISODE + 1) * episodes, cfg.horizon, cfg.batch_size)
    for _ in range(episodes):
        buf.add(
            {
                "obs": torch.randn(EPISODE + 1, obs_dim, generator=g),
                "action": torch.rand(EPISODE + 1, act_dim, generator=g) * 2 - 1,
                "reward": torch.rand(EPISODE + 1, generator=g),
                "terminated": torch.zeros(EPISODE + 1),
            }
        )
    return buf


def time_interleaved(cases: dict[str, Callable[[], Any]], repeats: int, warmup: int = 3) -> dict[str, dict[str, float]]:
    """Run every case once per round, ``warmup`` rounds untimed then ``repeats`` timed; per case
    the median, min and max seconds."""
    times: dict[str, list[float]] = {name: [] for name in cases}
    for i in range(warmup + repeats):
        for name, fn in cases.items():
            start = time.perf_counter()
            fn()
            if i >= warmup:
                times[name].append(time.perf_counter() - start)
    return {
        name: {"median_s": statistics.median(t), "min_s": min(t), "max_s": max(t), "n": len(t)}
        for name, t in times.items()
    }


def bench_tdmpc2(
    task: str = "dmc/dog-run",
    model_size: int = 5,
    batch_size: int = 256,
    repeats: int = 20,
    warmup: int = 3,
    threads: int = 2,
    device: str = "cpu",
    rho: float = 2.5e-5,
    compile: bool = False,
) -> dict[str, Any]:
    if threads > 0:
        torch.set_num_threads(threads)
    obs_dim, act_dim = _shapes(task)
    dev = torch.device(device)
    base_cfg = build(
        TDMPC2Config,
        {"task": task, "model_size": model_size, "batch_size": batch_size, "sam.rho": 0.0, "compile": compile},
    )
    torch.manual_seed(0)
    plain = TDMPC2Agent(base_cfg, obs_dim, act_dim, EPISODE, False, dev)
    agents = {"off": plain}
    for mode in ("term", "full"):
        cfg = copy.deepcopy(base_cfg)
        cfg.sam.rho, cfg.sam.mode = rho, mode
        agent = TDMPC2Agent(cfg, obs_dim, act_dim, EPISODE, False, dev)
        agent.load_state_dict(copy.deepcopy(plain.state_dict()))
        agents[mode] = agent
    buffer = _filled_buffer(obs_dim, act_dim, base_cfg)
    rng = np.random.default_rng(0)
    obs = torch.randn(obs_dim)
    cases: dict[str, Callable[[], Any]] = {
        f"update_{k}": (lambda a=a: a.update(buffer.sample(rng))) for k, a in agents.items()
    }
    cases["act"] = lambda: plain.act(obs, t0=False, eval_mode=False)
    timed = time_interleaved(cases, repeats, warmup)
    off = timed["update_off"]["median_s"]
    return {
        "benchmark": "tdmpc2",
        "flatwm": flatwm.__version__,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "device": str(dev),
        "threads": torch.get_num_threads(),
        "task": task,
        "obs_dim": obs_dim,
        "action_dim": act_dim,
        "model_size": model_size,
        "parameters": plain.model.parameter_counts()["total"],
        "batch_size": batch_size,
        "mppi_iterations": plain.mppi.iterations,
        "sam_rho": rho,
        "compile": compile,
        "repeats": repeats,
        "warmup": warmup,
        "timings": timed,
        "term_over_off": timed["update_term"]["median_s"] / off,
        "full_over_off": timed["update_full"]["median_s"] / off,
    }
