"""Quick start: SAM on the dynamics loss of a small world model, and how flat it ended up.

A latent world model (encoder -> dynamics -> reward, as in TD-MPC2) learns a nonlinear
controlled system from logged transitions. It is trained twice from the same initialisation:
plain Adam, and Adam with SAM applied to the consistency (dynamics) loss only. Then the top
Hessian eigenvalues and the first-order sharpness of the held-out dynamics loss are compared.

    python examples/quickstart.py [--steps 400] [--rho 0.05] [--threads 2]
"""

from __future__ import annotations

import argparse
import copy
import time

import torch
from torch import Tensor, nn
from torch.func import functional_call

from flatwm.diagnostics import first_order_sharpness, hessian_top_eigenvalues
from flatwm.optim import sam_objective

OBS, ACT, LATENT, HORIZON = 12, 2, 8, 3


def simulate(episodes: int, length: int, seed: int) -> dict[str, Tensor]:
    """Rollouts of a damped, actuated two-link-like system seen through a fixed random projection."""
    g = torch.Generator().manual_seed(seed)
    system = torch.Generator().manual_seed(7)  # the same system for every data set
    mixing = torch.randn(4, 4, generator=system) / 2
    project = torch.randn(4, OBS, generator=system) / 2
    state = torch.randn(episodes, 4, generator=g)
    obs, actions, rewards = [], [], []
    for _ in range(length):
        action = torch.rand(episodes, ACT, generator=g) * 2 - 1
        obs.append(torch.tanh(state @ project))
        actions.append(action)
        rewards.append(-(state[:, :2] ** 2).sum(-1, keepdim=True) - 0.1 * (action**2).sum(-1, keepdim=True))
        drive = torch.cat([action, action.flip(-1)], -1)
        state = 0.95 * state + 0.2 * torch.sin(state @ mixing) + 0.3 * drive
    obs.append(torch.tanh(state @ project))
    return {"obs": torch.stack(obs), "action": torch.stack(actions), "reward": torch.stack(rewards)}


def windows(data: dict[str, Tensor], size: int, g: torch.Generator) -> dict[str, Tensor]:
    """``size`` random windows of HORIZON steps, time-major like a replay buffer's samples."""
    length, episodes = data["action"].shape[:2]
    t0 = torch.randint(0, length - HORIZON + 1, (size,), generator=g)
    ep = torch.randint(0, episodes, (size,), generator=g)
    steps = t0[None] + torch.arange(HORIZON + 1)[:, None]
    return {
        "obs": data["obs"][steps, ep[None]],
        "action": data["action"][steps[:-1], ep[None]],
        "reward": data["reward"][steps[:-1], ep[None]],
    }


class WorldModel(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(OBS, 64), nn.Mish(), nn.Linear(64, LATENT))
        self.dynamics = nn.Sequential(nn.Linear(LATENT + ACT, 128), nn.Mish(), nn.Linear(128, LATENT))
        self.reward = nn.Sequential(nn.Linear(LATENT + ACT, 64), nn.Mish(), nn.Linear(64, 1))

    def next(self, z: Tensor, a: Tensor, params: dict[str, Tensor] | None = None) -> Tensor:
        za = torch.cat([z, a], -1)
        return self.dynamics(za) if params is None else functional_call(self.dynamics, params, (za,))


def consistency(
    wm: WorldModel, z0: Tensor, batch: dict[str, Tensor], params: dict[str, Tensor] | None = None
) -> Tensor:
    """Rolled-out latents against encoded next observations (no gradient into the targets)."""
    targets = wm.encoder(batch["obs"][1:]).detach()
    z, loss = z0, z0.new_zeros(())
    for t in range(HORIZON):
        z = wm.next(z, batch["action"][t], params)
        loss = loss + 0.5**t * ((z - targets[t]) ** 2).mean()
    return loss / HORIZON


def losses(wm: WorldModel, batch: dict[str, Tensor]) -> tuple[dict[str, Tensor], Tensor]:
    z = wm.encoder(batch["obs"][:-1])
    reward = wm.reward(torch.cat([z, batch["action"]], -1))
    return {"consistency": consistency(wm, z[0], batch), "reward": ((reward - batch["reward"]) ** 2).mean()}, z[0]


def train(wm: WorldModel, data: dict[str, Tensor], steps: int, rho: float) -> float:
    opt = torch.optim.Adam(wm.parameters(), lr=3e-3)
    dynamics = dict(wm.dynamics.named_parameters())
    g = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    for _ in range(steps):
        batch = windows(data, 256, g)
        terms, z0 = losses(wm, batch)
        # The three lines that make it SAM on the dynamics loss only:
        total, _ = sam_objective(
            terms,
            "consistency",
            dynamics,
            lambda p: consistency(wm, z0, batch, p),
            rho,
            scales={"consistency": 20.0, "reward": 0.1},
        )
        opt.zero_grad()
        total.backward()
        opt.step()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=400, help="gradient steps per model")
    parser.add_argument("--rho", type=float, default=0.05, help="SAM radius on the dynamics parameters")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    args = parser.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    data, held_out = simulate(64, 100, seed=0), simulate(16, 100, seed=1)
    test_batch = windows(held_out, 1024, torch.Generator().manual_seed(1))
    initial = WorldModel()
    header = ("", "train s", "test dyn loss", "top-3 Hessian eigenvalues (dynamics)", "R1(0.05)")
    print("{:10s} {:>8s} {:>14s} {:>40s} {:>10s}".format(*header))
    for name, rho in (("adam", 0.0), (f"sam {args.rho:g}", args.rho)):
        wm = copy.deepcopy(initial)
        seconds = train(wm, data, args.steps, rho)
        z0 = wm.encoder(test_batch["obs"][0]).detach()

        def dynamics_loss(wm: WorldModel = wm, z0: Tensor = z0) -> Tensor:
            return consistency(wm, z0, test_batch)

        with torch.no_grad():
            test_loss = float(dynamics_loss())
        eig = hessian_top_eigenvalues(dynamics_loss, wm.dynamics, k=3)
        r1 = first_order_sharpness(dynamics_loss, wm.dynamics, rho=0.05)
        print(f"{name:10s} {seconds:8.1f} {test_loss:14.5f} {str([round(e, 4) for e in eig]):>40s} {r1:10.2e}")


if __name__ == "__main__":
    main()
