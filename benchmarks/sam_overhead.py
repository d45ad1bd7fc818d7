"""SAM's compute overhead on CPU, measured interleaved in one process.

1. ``mlp``: a 5.2M-parameter MLP at batch 256: a plain Adam step against a SAM(Adam) step that
   perturbs every weight (two forward-backward passes).
2. ``world_model``: an encoder -> dynamics -> reward/Q model of about 5M parameters, with a
   3-step latent rollout: plain Adam, term-targeted SAM (dynamics loss, dynamics weights: only
   the rollout is run twice) and full SAM (every weight, whole loss twice).

Medians over interleaved repeats (the machine is shared and noisy), written to
``benchmarks/results/sam_overhead.json``.

    python benchmarks/sam_overhead.py [--repeats 30] [--threads 2]
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
from collections.abc import Callable
from pathlib import Path

import torch
from torch import Tensor, nn
from torch.func import functional_call

import flatwm
from flatwm.bench import time_interleaved
from flatwm.optim import SAM, sam_objective

RESULTS = Path(__file__).parent / "results" / "sam_overhead.json"


def mlp(widths: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(a, b), nn.Mish()]
    return nn.Sequential(*layers[:-1])


def count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def bench_mlp(repeats: int) -> dict:
    torch.manual_seed(0)
    base = mlp([512, 1024, 1024, 1024, 1024, 1024, 512])
    x, y = torch.randn(256, 512), torch.randn(256, 512)
    plain_model, sam_model = copy.deepcopy(base), copy.deepcopy(base)
    adam = torch.optim.Adam(plain_model.parameters(), lr=1e-4)
    sam = SAM(sam_model.parameters(), torch.optim.Adam, rho=0.05, lr=1e-4)

    def loss(model: nn.Module) -> Tensor:
        return ((model(x) - y) ** 2).mean()

    def adam_step() -> None:
        adam.zero_grad()
        loss(plain_model).backward()
        adam.step()

    def sam_step() -> None:
        sam.zero_grad()
        loss(sam_model).backward()
        sam.step(lambda: loss(sam_model).backward())

    t = time_interleaved({"adam": adam_step, "sam": sam_step}, repeats)
    adam_s, sam_s = t["adam"]["median_s"], t["sam"]["median_s"]
    return {
        "params": count(base),
        "batch": 256,
        "adam_median_s": adam_s,
        "sam_median_s": sam_s,
        "ratio": sam_s / adam_s,
    }


class WorldModel(nn.Module):
    """TD-MPC2-shaped (size-5-like widths): the dynamics is a fraction of the weights and compute."""

    def __init__(self, obs: int = 223, act: int = 38, latent: int = 512, hidden: int = 512, num_q: int = 5) -> None:
        super().__init__()
        self.encoder = mlp([obs, 256, latent])
        self.dynamics = mlp([latent + act, hidden, hidden, latent])
        self.reward = mlp([latent + act, hidden, hidden, 101])
        self.qs = nn.ModuleList(mlp([latent + act, hidden, hidden, 101]) for _ in range(num_q))
        self.pi = mlp([latent, hidden, hidden, 2 * act])


def bench_world_model(repeats: int, horizon: int = 3, batch: int = 256) -> dict:
    torch.manual_seed(0)
    base = WorldModel()
    obs = torch.randn(horizon + 1, batch, 223)
    act = torch.rand(horizon, batch, 38) * 2 - 1
    target_bins = torch.randint(0, 101, (horizon, batch))

    def terms(wm: WorldModel) -> tuple[dict[str, Tensor], Callable[[dict[str, Tensor]], Tensor]]:
        """The loss terms at w, and the consistency term as a function of the dynamics weights."""
        z0 = wm.encoder(obs[0])
        targets = wm.encoder(obs[1:]).detach()

        def consistency(params: dict[str, Tensor] | None) -> tuple[Tensor, Tensor]:
            z, zs, loss = z0, [], z0.new_zeros(())
            for t in range(horizon):
                za = torch.cat([z, act[t]], -1)
                z = wm.dynamics(za) if params is None else functional_call(wm.dynamics, params, (za,))
                zs.append(z)
                loss = loss + 0.5**t * ((z - targets[t]) ** 2).mean()
            return loss / horizon, torch.stack(zs)

        cons, zs = consistency(None)
        za = torch.cat([torch.cat([z0[None], zs[:-1]]), act], -1)
        ce = nn.functional.cross_entropy
        out = {
            "consistency": cons,
            "reward": ce(wm.reward(za).flatten(0, 1), target_bins.flatten()),
            "value": sum(ce(q(za).flatten(0, 1), target_bins.flatten()) for q in wm.qs) / len(wm.qs),
        }
        return out, lambda p: consistency(p)[0]

    scales = {"consistency": 20.0, "reward": 0.1, "value": 0.1}
    models = {name: copy.deepcopy(base) for name in ("adam", "term_sam", "full_sam")}
    adam = {name: torch.optim.Adam(m.parameters(), lr=3e-4) for name, m in models.items() if name != "full_sam"}
    full = SAM(models["full_sam"].parameters(), torch.optim.Adam, rho=0.05, lr=3e-4)
    dyn = dict(models["term_sam"].dynamics.named_parameters())

    def weighted(losses: dict[str, Tensor]) -> Tensor:
        return sum(scales[k] * v for k, v in losses.items())

    def adam_step() -> None:
        adam["adam"].zero_grad()
        weighted(terms(models["adam"])[0]).backward()
        adam["adam"].step()

    def term_sam_step() -> None:
        losses, reevaluate = terms(models["term_sam"])
        total, _ = sam_objective(losses, "consistency", dyn, reevaluate, 0.05, scales=scales)
        adam["term_sam"].zero_grad()
        total.backward()
        adam["term_sam"].step()

    def full_sam_step() -> None:
        full.zero_grad()
        weighted(terms(models["full_sam"])[0]).backward()
        full.step(lambda: weighted(terms(models["full_sam"])[0]).backward())

    t = time_interleaved({"adam": adam_step, "term_sam": term_sam_step, "full_sam": full_sam_step}, repeats)
    med = {k: v["median_s"] for k, v in t.items()}
    return {
        "params": count(base),
        "dynamics_params": count(base.dynamics),
        "batch": batch,
        "horizon": horizon,
        "adam_median_s": med["adam"],
        "term_sam_median_s": med["term_sam"],
        "full_sam_median_s": med["full_sam"],
        "term_sam_ratio": med["term_sam"] / med["adam"],
        "full_sam_ratio": med["full_sam"] / med["adam"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=30, help="timed repeats per case (after 3 warm-ups)")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--out", type=Path, default=RESULTS, help="where to write the JSON results")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    results = {
        "benchmark": "sam_overhead",
        "flatwm": flatwm.__version__,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "threads": args.threads,
        "repeats": args.repeats,
        "mlp": bench_mlp(args.repeats),
        "world_model": bench_world_model(args.repeats),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
