"""How much of SAM's perturbation survives float32, at the paper's radii.

For TD-MPC2's dynamics weights w and the consistency loss's gradient g on one batch, SAM adds
e = rho g / ||g||. In float32 a weight changes only where |e_i| is above half its spacing (ulp),
and the gradient at w + e differs from that at w only by what the change moves. Per model and
radius, this writes:

- ``fraction_changed``: the share of dynamics weights whose float32 value w + e differs from w;
- ``gradient_change``: ||g(w + e) - g(w)|| / ||g(w)||, the consistency gradient's relative change.

Beside them, the float noise floor of the same gradient, with the source of each noise named:

- ``rerun``: computed again in the same process (0: a deterministic rerun is bit-identical);
- ``threads``: 1 thread against 2;
- ``kernels``: the fused CPU kernels against the eager blocks.

Models: official TD-MPC2 initialisation at sizes 1 and 5, on the shapes of dmc/humanoid-run,
dmc/dog-run and humanoidbench/h1hand-run, one batch of 256 windows of horizon 3 with N(0, 1)
observations and uniform actions (seed 0). With ``--checkpoint`` (repeatable), also the trained
weights of runs (their own observation shapes, the same kind of batch).

    python docs/results/radius-resolution/resolution.py [--checkpoint RUN_DIR ...] [--out resolution.csv]
    python docs/results/radius-resolution/resolution.py --add --checkpoint RUN_DIR   # one more model
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from flatwm.agents.tdmpc2 import TDMPC2Agent, TDMPC2Config
from flatwm.config import build, from_dict
from flatwm.nn import cpu_kernels
from flatwm.train import checkpoint

HERE = Path(__file__).parent
RADII = [1e-2, 1e-3, 2.5e-5, 5e-6, 5e-7, 1e-7, 5e-8, 1e-8]
SHAPES = {"dmc/humanoid-run": (67, 21), "dmc/dog-run": (223, 38), "humanoidbench/h1hand-run": (151, 61)}
H, B = 3, 256


def batch_for(obs_dim: int, act_dim: int) -> dict[str, Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "obs": torch.randn(H + 1, B, obs_dim, generator=g),
        "action": torch.rand(H, B, act_dim, generator=g) * 2 - 1,
        "reward": torch.rand(H, B, 1, generator=g),
        "terminated": torch.zeros(H, B, 1),
    }


def gradient(agent: TDMPC2Agent, batch: dict[str, Tensor]) -> list[Tensor]:
    loss_fn, params, _ = agent.dynamics_loss(batch)
    return list(torch.autograd.grad(loss_fn(), list(params.values())))


def flat(ts: list[Tensor]) -> Tensor:
    return torch.cat([t.reshape(-1).double() for t in ts])


def rel(a: list[Tensor], b: list[Tensor]) -> float:
    return float((flat(a) - flat(b)).norm() / flat(b).norm())


def measure(agent: TDMPC2Agent, batch: dict[str, Tensor], model: str, weights: str) -> list[dict[str, Any]]:
    torch.set_num_threads(1)
    params = list(agent.model.dynamics.parameters())
    g = gradient(agent, batch)
    noise = {"rerun": rel(gradient(agent, batch), g)}
    torch.set_num_threads(2)
    noise["threads"] = rel(gradient(agent, batch), g)
    torch.set_num_threads(1)
    cpu_kernels.set_enabled(False)
    noise["kernels"] = rel(gradient(agent, batch), g)
    cpu_kernels.set_enabled(True)
    norm = flat(g).norm()
    rows = []
    for rho in RADII:
        saved = [p.detach().clone() for p in params]
        with torch.no_grad():
            for p, gi in zip(params, g):
                p.add_(gi * (rho / norm).to(gi.dtype))
        changed = sum(int((p != s).sum()) for p, s in zip(params, saved)) / sum(p.numel() for p in params)
        moved = rel(gradient(agent, batch), g)
        with torch.no_grad():
            for p, s in zip(params, saved):
                p.copy_(s)
        rows.append(
            {
                "model": model,
                "weights": weights,
                "rho": rho,
                "fraction_changed": changed,
                "gradient_change": moved,
                **{f"noise_{k}": v for k, v in noise.items()},
            }
        )
    return rows


def initial(task: str, size: int) -> tuple[TDMPC2Agent, dict[str, Tensor]]:
    obs_dim, act_dim = SHAPES[task]
    cfg = build(TDMPC2Config, {"task": task, "model_size": size, "batch_size": B, "horizon": H, "sam.rho": 0.0})
    torch.manual_seed(0)
    agent = TDMPC2Agent(
        cfg, obs_dim, act_dim, 1000, episodic=task.startswith("humanoidbench"), device=torch.device("cpu")
    )
    return agent, batch_for(obs_dim, act_dim)


def trained(run_dir: Path) -> tuple[TDMPC2Agent, dict[str, Tensor], str]:
    state = checkpoint.load(run_dir / checkpoint.CHECKPOINT)
    # an offline run's checkpoint holds the TD-MPC2 config plus its own keys: the agent takes the former
    keys = {f.name for f in dataclasses.fields(TDMPC2Config)}
    saved = {k: v for k, v in state["config"].items() if k in keys}
    cfg = from_dict(TDMPC2Config, {**saved, "device": "cpu", "batch_size": B, "horizon": H})
    model = state["agent"]["model"]
    obs_dim = model["encoder.0.weight"].shape[1]
    act_dim = model["dynamics.0.weight"].shape[1] - cfg.latent_dim  # the dynamics read [z, a]
    agent = TDMPC2Agent(
        cfg, obs_dim, act_dim, 500, episodic="termination_head.0.weight" in model, device=torch.device("cpu")
    )
    agent.load_state_dict(state["agent"])
    return agent, batch_for(obs_dim, act_dim), f"{cfg.task} size {cfg.model_size}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, action="append", default=[], help="a run directory (repeatable)")
    parser.add_argument("--out", type=Path, default=HERE / "resolution.csv")
    parser.add_argument(
        "--add", action="store_true", help="measure only the --checkpoint runs, added to (or replacing theirs in) --out"
    )
    args = parser.parse_args()
    rows: list[dict[str, Any]] = []
    if args.add:
        names = {f"trained: {r.name}" for r in args.checkpoint}
        rows = [r for r in csv.DictReader(args.out.open()) if r["weights"] not in names]
    else:
        for size in (1, 5):
            for task in SHAPES:
                agent, batch = initial(task, size)
                rows += measure(agent, batch, f"{task} size {size}", "initialisation")
                print(f"done: {task} size {size}", flush=True)
    for run_dir in args.checkpoint:
        agent, batch, model = trained(run_dir)
        rows += measure(agent, batch, model, f"trained: {run_dir.name}")
        print(f"done: {run_dir}", flush=True)
    with args.out.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {args.out} ({len(rows)} rows)")


if __name__ == "__main__":
    main()
