"""MPPI in latent space, as TD-MPC2 plans (Hansen et al., 2024).

Candidate action sequences come from a Gaussian (warm-started from the previous plan shifted by
one step) and from rollouts of the policy prior; each is scored by the discounted predicted
rewards plus a terminal value, and the Gaussian is refit to the score-weighted elites.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from flatwm.world_models.tdmpc2 import TDMPC2WorldModel


@dataclass(frozen=True)
class MPPIConfig:
    horizon: int = 3
    iterations: int = 6
    num_samples: int = 512
    num_elites: int = 64
    num_pi_trajs: int = 24
    min_std: float = 0.05
    max_std: float = 2.0
    temperature: float = 0.5


def two_heads(num_q: int, generator: torch.Generator | None = None) -> list[int]:
    """Two distinct Q-heads drawn uniformly (the official min/avg over a random pair)."""
    return torch.randperm(num_q, generator=generator)[:2].tolist()


@torch.no_grad()
def rollout(wm: TDMPC2WorldModel, z: Tensor, actions: Tensor, discount: float) -> tuple[Tensor, Tensor, Tensor]:
    """The discounted predicted rewards of ``actions`` (H, N, A) from ``z`` (N, L), or from one
    latent (1, L) that all N sequences start from, the still-alive mask (1 without a termination
    head) and the final latents: (N, 1), (N, 1), (N, L)."""
    h, n = actions.shape[0], actions.shape[1]
    latents = [z]
    for t in range(h):
        latents.append(wm.next(latents[-1], actions[t]))
    # Only the dynamics chain is sequential: the rewards (and terminations) of the H steps are
    # predicted in one batch of H N rows, the same numbers as step by step in fewer, larger
    # products; a shared first latent's step goes alone, by the cheaper shared-row product.
    first = int(z.shape[0] != n)
    logits = [wm.reward(z, actions[0])] if first else []
    if h > first:
        logits.append(wm.reward(torch.cat(latents[first:-1]), actions[first:].reshape(-1, actions.shape[-1])))
    reward = wm.two_hot.decode(torch.cat(logits)).view(h, n, 1)
    ret = torch.zeros(n, 1, dtype=z.dtype, device=z.device)
    alive = torch.ones_like(ret)
    survives = None
    if wm.termination_head is not None:
        survives = (torch.sigmoid(wm.termination(torch.cat(latents[1:]))) <= 0.5).to(ret).view(h, n, 1)
    scale = 1.0
    for t in range(h):
        ret = ret + scale * alive * reward[t]
        scale *= discount
        if survives is not None:
            alive = alive * survives[t]
    return ret, alive, latents[-1]


@torch.no_grad()
def terminal_value(
    wm: TDMPC2WorldModel, ret: Tensor, alive: Tensor, z: Tensor, horizon: int, discount: float
) -> Tensor:
    """``ret`` plus the discounted terminal value: the average of two random Q-heads at the
    policy's action in ``z``. Returns (N, 1)."""
    scale = 1.0
    for _ in range(horizon):  # discount^H as a running product, as the rewards were discounted
        scale *= discount
    action, _ = wm.pi(z)
    return ret + scale * alive * wm.Q_value(z, action, two_heads(wm.dims.num_q), "avg")


@torch.no_grad()
def estimate_value(wm: TDMPC2WorldModel, z: Tensor, actions: Tensor, discount: float) -> Tensor:
    """Discounted predicted rewards of ``actions`` (H, N, A) from ``z`` (N, L) plus the terminal
    value: the average of two random Q-heads at the policy's action. Returns (N, 1)."""
    return terminal_value(wm, *rollout(wm, z, actions, discount), actions.shape[0], discount)


@torch.no_grad()
def plan(
    wm: TDMPC2WorldModel,
    z: Tensor,
    prev_mean: Tensor | None,
    cfg: MPPIConfig,
    discount: float,
    eval_mode: bool,
) -> tuple[Tensor, Tensor]:
    """One MPPI decision from the latent ``z`` (1, L).

    ``prev_mean`` (H, A) is the previous decision's mean, shifted here by one step (None on the
    first step of an episode). Returns the action (A,) and the new mean (H, A) to warm-start the
    next call. In eval mode the action is the chosen elite's first action; otherwise Gaussian
    noise with the final std is added.
    """
    h, a_dim, n, n_pi = cfg.horizon, wm.dims.action_dim, cfg.num_samples, cfg.num_pi_trajs
    device, dtype = z.device, z.dtype
    actions = torch.empty(h, n, a_dim, device=device, dtype=dtype)
    # z stays one row: the rollouts' first steps take it as a row shared by all their sequences
    if n_pi > 0:
        z_pi = z
        for t in range(h - 1):
            actions[t, :n_pi], _ = wm.pi(z_pi.expand(n_pi, -1))
            z_pi = wm.next(z_pi, actions[t, :n_pi])
        actions[-1, :n_pi], _ = wm.pi(z_pi.expand(n_pi, -1))
    mean = torch.zeros(h, a_dim, device=device, dtype=dtype)
    if prev_mean is not None:
        mean[:-1] = prev_mean[1:]
    std = torch.full((h, a_dim), cfg.max_std, device=device, dtype=dtype)
    # The policy's trajectories are the same in every iteration: their rewards are predicted once.
    # Their terminal values are drawn afresh each iteration with the rest, in one batch, so the
    # random draws are those of scoring all samples together.
    fixed = rollout(wm, z, actions[:, :n_pi], discount) if n_pi > 0 else None
    for _ in range(cfg.iterations):
        noise = torch.randn(h, n - n_pi, a_dim, device=device, dtype=dtype)
        actions[:, n_pi:] = (mean.unsqueeze(1) + std.unsqueeze(1) * noise).clamp(-1, 1)
        parts = rollout(wm, z, actions[:, n_pi:], discount)
        if fixed is not None:
            parts = tuple(torch.cat(pair) for pair in zip(fixed, parts))
        value = terminal_value(wm, *parts, h, discount).nan_to_num(0)
        elite_idx = torch.topk(value.squeeze(1), cfg.num_elites, dim=0).indices
        elite_value, elite_actions = value[elite_idx], actions[:, elite_idx]
        score = torch.exp(cfg.temperature * (elite_value - elite_value.max(0).values))
        score = score / score.sum(0)
        mean = (score.unsqueeze(0) * elite_actions).sum(1) / (score.sum(0) + 1e-9)
        std = ((score.unsqueeze(0) * (elite_actions - mean.unsqueeze(1)) ** 2).sum(1) / (score.sum(0) + 1e-9)).sqrt()
        std = std.clamp(cfg.min_std, cfg.max_std)
    # one elite by its score: the official Gumbel-max draw, and torch's multinomial takes the argmax
    # of p / Exp(1) over the same exponential draws, so equal seeds pick the same elite
    choice = torch.multinomial(score.squeeze(1), 1)
    action = elite_actions[0, choice[0]]
    if not eval_mode:
        action = action + std[0] * torch.randn(a_dim, device=device, dtype=dtype)
    return action.clamp(-1, 1), mean
