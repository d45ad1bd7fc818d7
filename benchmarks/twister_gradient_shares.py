"""Where the gradient of TWISTER's world-model loss lives: each module's share of its squared norm.

``sam.target=world_model`` perturbs every world-model parameter along the gradient of the whole
weighted loss, so a module's share of that gradient's squared norm is its share of the SAM
perturbation's squared length. Measured at initialisation (seed 0) in training mode, on windows
of real frames of a game played with random actions, for each preset; written to
``benchmarks/results/twister_gradient_shares.json``.

    python benchmarks/twister_gradient_shares.py [--presets tiny,paper] [--batches 3] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flatwm.agents.twister import TwisterAgent, TwisterConfig
from flatwm.buffers import StreamBuffer
from flatwm.config import build
from flatwm.envs import make
from flatwm.world_models.twister import COMPONENTS

RESULTS = Path(__file__).parent / "results"


def played(task: str, steps: int, seed: int) -> tuple[Any, list[tuple[torch.Tensor, torch.Tensor, float, float, bool]]]:
    """``steps`` random-action steps of ``task`` as (obs, action, reward, terminated, is_first), with
    the episode's reset entries, as the training loop stores them."""
    env, rng = make(task, seed), np.random.default_rng(seed)
    none = torch.zeros(env.action_dim)
    entries, done = [], True
    while len(entries) < steps:
        if done:
            entries.append((env.reset(), none, 0.0, 0.0, True))
        action = env.sample_action(rng)
        obs, reward, done, info = env.step(action)
        entries.append((obs, action, reward, info["terminated"], False))
    return env, entries


def shares(agent: TwisterAgent, batch: dict[str, torch.Tensor]) -> dict[str, Any]:
    """Each module's squared gradient norm of the weighted world-model loss, and its share."""
    agent.model.train()
    terms, _ = agent._wm_losses(batch, None)
    total = sum(agent.scales[k] * v.float() for k, v in terms.items())
    squared = {}
    for name in COMPONENTS:
        params = list(agent.model.component(name).parameters())
        grads = torch.autograd.grad(total, params, retain_graph=True, allow_unused=True)
        squared[name] = float(sum((g.double() ** 2).sum() for g in grads if g is not None))
    whole = sum(squared.values())
    return {
        "loss": float(total.detach()),
        "squared_norm": squared,
        "share": {k: v / whole for k, v in squared.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="atari/Pong")
    parser.add_argument("--presets", default="tiny,paper", help="comma-separated presets")
    parser.add_argument("--batches", type=int, default=3, help="replayed batches per preset")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--out", type=Path, default=RESULTS / "twister_gradient_shares.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    out: dict[str, Any] = {
        "benchmark": "twister_gradient_shares",
        "task": args.task,
        "torch": torch.__version__,
        "threads": args.threads,
        "presets": {},
    }
    for preset in args.presets.split(","):
        cfg = build(TwisterConfig, {"task": args.task, "preset": preset})
        env, entries = played(args.task, 8 * cfg.seq_len, seed=0)
        buffer = StreamBuffer(len(entries), cfg.seq_len, tuple(env.obs_shape), env.action_dim)
        for entry in entries:
            buffer.add(*entry)
        torch.manual_seed(0)
        agent = TwisterAgent(cfg, tuple(env.obs_shape), env.action_dim, torch.device("cpu"))
        g = np.random.default_rng(0)
        started = time.perf_counter()
        per_batch = [shares(agent, buffer.sample(g, cfg.batch_size)) for _ in range(args.batches)]
        mean = {k: float(np.mean([b["share"][k] for b in per_batch])) for k in COMPONENTS}
        out["presets"][preset] = {
            "parameters": agent.parameter_counts(),
            "batch_size": cfg.batch_size,
            "seq_len": cfg.seq_len,
            "mean_share": mean,
            "batches": per_batch,
            "seconds": time.perf_counter() - started,
        }
        env.close()
        print(preset + ": " + ", ".join(f"{k} {100 * v:.3g}%" for k, v in mean.items()))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
