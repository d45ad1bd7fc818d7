"""A TD-MPC2 world model's errors on fixed windows of recorded episodes (the offline study's metrics).

Each metric is measured on a fixed set of windows, the same at every measurement and for every
run of a dataset, so that curves and arms compare like for like:

* the open-loop latent error for ``k = 1..K``: the dynamics rolled ``k`` steps from the encoded
  ``z_t`` under the logged actions, against the encoded ``z_{t+k}`` (MSE averaged over latent
  dimensions and windows, as TD-MPC2's consistency loss; ``k = 1`` is the one-step error);
* the reward error along the same rollouts: ``|R(z-hat_{t+k-1}, a_{t+k-1}) - r_{t+k-1}|`` in the
  task's reward units (two-hot decoded), ``z-hat_t = z_t``;
* the consistency loss at the training horizon H exactly as the update computes it (weights
  rho^t, divided by H; not multiplied by ``consistency_coef``);
* the value error of Q (the mean over all Q-heads, decoded) at the logged ``(s_t, a_t)`` against
  the discounted Monte-Carlo return of the logged rewards from ``t``. It is the return of the
  behaviour that collected the data, while TD-MPC2's Q is trained towards its own policy's value:
  the two differ by construction, so this is an error against a fixed yardstick shared by every
  arm, not an estimate of Q's error against its own target. Starts whose episode was cut before
  the return's remaining weight ``gamma^(T - t)`` fell to ``tail`` are left out (an episode that
  terminated gives complete returns from every start).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

CHUNK = 512  # windows per forward pass


@dataclass
class Windows:
    """``obs`` (K+1, N, O); ``action`` (K, N, A), ``reward`` and ``terminated`` (K, N)."""

    obs: Tensor
    action: Tensor
    reward: Tensor
    terminated: Tensor

    @property
    def count(self) -> int:
        return int(self.obs.shape[1])

    def head(self, length: int) -> Windows:
        return Windows(self.obs[: length + 1], self.action[:length], self.reward[:length], self.terminated[:length])

    def chunk(self, i: int, size: int) -> Windows:
        s = slice(i, i + size)
        return Windows(self.obs[:, s], self.action[:, s], self.reward[:, s], self.terminated[:, s])

    def batch(self) -> dict[str, Tensor]:
        """The windows as the time-major batch an update takes (reward and terminated (K, N, 1))."""
        return {
            "obs": self.obs,
            "action": self.action,
            "reward": self.reward.unsqueeze(-1),
            "terminated": self.terminated.unsqueeze(-1),
        }


def evenly(total: int, count: int) -> list[int]:
    """``min(count, total)`` indices spread evenly over ``range(total)``, in order."""
    if count >= total:
        return list(range(total))
    return sorted({int(i) for i in np.linspace(0, total - 1, count).round()})


def fixed_windows(episodes: list[dict[str, Tensor]], length: int, count: int) -> Windows:
    """``count`` windows of ``length`` transitions spread evenly over every start of every episode
    (all of them when there are fewer)."""
    starts = [(e, t) for e, ep in enumerate(episodes) for t in range(int(ep["obs"].shape[0]) - length)]
    if not starts:
        longest = max(int(ep["obs"].shape[0]) - 1 for ep in episodes) if episodes else 0
        raise ValueError(f"no episode holds a window of {length} transitions (the longest has {longest})")
    chosen = [starts[i] for i in evenly(len(starts), count)]

    def take(key: str, first: int, span: int) -> Tensor:
        return torch.stack([episodes[e][key][t + first : t + first + span] for e, t in chosen], 1)

    return Windows(
        take("obs", 0, length + 1), take("action", 1, length), take("reward", 1, length), take("terminated", 1, length)
    )


@torch.no_grad()
def rollout_errors(agent, windows: Windows) -> dict[str, list[float] | float]:  # noqa: ANN001 - a TDMPC2Agent
    """Per ``k = 1..K``: the open-loop latent MSE and the mean absolute reward error; and the
    consistency loss at the agent's training horizon on the windows' first H steps."""
    m, device = agent.model, agent.device
    K, H = windows.action.shape[0], agent.cfg.horizon
    latent, reward, consistency = torch.zeros(K, dtype=torch.float64), torch.zeros(K, dtype=torch.float64), 0.0
    for i in range(0, windows.count, CHUNK):
        w = windows.chunk(i, CHUNK)
        obs, action, r = w.obs.to(device), w.action.to(device), w.reward.to(device)
        n = obs.shape[1]
        targets = m.encode(obs[1:])
        z = m.encode(obs[0])
        if K >= H:
            batch = {"obs": obs[: H + 1], "action": action[:H]}
            consistency += float(agent._consistency(z, batch, targets[:H], None)[0]) * n
        for k in range(K):
            r_hat = m.two_hot.decode(m.reward(z, action[k])).squeeze(-1)
            reward[k] += (r_hat - r[k]).abs().double().sum().cpu()
            z = m.next(z, action[k])
            latent[k] += ((z - targets[k]) ** 2).mean(-1).double().sum().cpu()
    n = windows.count
    out: dict[str, list[float] | float] = {
        "latent": (latent / n).tolist(),
        "reward": (reward / n).tolist(),
    }
    if K >= H:
        out["consistency"] = consistency / n
    return out


def discounted_returns(rewards: np.ndarray, discount: float) -> np.ndarray:
    """``G_t = sum_i discount^i r_{t+i}`` for every t of one episode's rewards (float64)."""
    out = np.zeros(len(rewards) + 1)
    for t in range(len(rewards) - 1, -1, -1):
        out[t] = rewards[t] + discount * out[t + 1]
    return out[:-1]


VALUE_TAIL = 0.05  # a cut return counts where the part it lacks weighs at most this: gamma^(T - t) <= 0.05


def complete_starts(length: int, terminated: bool, discount: float, tail: float) -> int:
    """How many of an episode's ``length`` starts have a return complete to within ``tail``: all
    of them when it terminated, else those with ``discount^(length - t) <= tail``."""
    if not 0 < tail < 1:
        raise ValueError(f"tail must be in (0, 1), got {tail!r}")
    if terminated or length == 0:
        return length
    need = math.ceil(math.log(tail) / math.log(discount)) if discount < 1 else math.inf
    return max(0, int(length - need + 1)) if need != math.inf else 0


def error_summary(errors: np.ndarray) -> dict[str, float]:
    """Mean |e|, the bias mean e, and mean |e - mean e| (the error with the bias removed)."""
    if len(errors) == 0:
        return {"mae": math.nan, "bias": math.nan, "centred_mae": math.nan}
    bias = float(errors.mean())
    return {"mae": float(np.abs(errors).mean()), "bias": bias, "centred_mae": float(np.abs(errors - bias).mean())}


def value_starts(episodes: list[dict[str, Tensor]], discount: float, tail: float) -> list[tuple[int, int, float]]:
    """``(episode, t, G_t)`` for every start whose return is complete or cut where its remaining
    weight ``discount^(T - t)`` is at most ``tail``."""
    out = []
    for e, ep in enumerate(episodes):
        rewards = ep["reward"][1:].double().numpy()
        T = len(rewards)
        n = complete_starts(T, T > 0 and float(ep["terminated"][-1]) > 0.5, discount, tail)
        g = discounted_returns(rewards, discount)
        out += [(e, t, float(g[t])) for t in range(n)]
    return out


@torch.no_grad()
def value_errors(agent, episodes: list[dict[str, Tensor]], tail: float, count: int) -> dict[str, float]:  # noqa: ANN001
    """Q(s_t, a_t) against the discounted return G_t from t, on ``count`` starts spread evenly over
    the valid ones (see :func:`value_starts`): with e = Q - G, the mean |e|, the bias mean e, the
    mean |e - mean e| (the error with the bias removed) and the mean |G|."""
    starts = value_starts(episodes, agent.discount, tail)
    if not starts:
        return {
            "value_mae": math.nan,
            "value_bias": math.nan,
            "value_centred_mae": math.nan,
            "value_return_scale": math.nan,
            "value_starts": 0,
        }
    chosen = [starts[i] for i in evenly(len(starts), count)]
    obs = torch.stack([episodes[e]["obs"][t] for e, t, _ in chosen]).to(agent.device)
    action = torch.stack([episodes[e]["action"][t + 1] for e, t, _ in chosen]).to(agent.device)
    g = torch.tensor([x for _, _, x in chosen], dtype=torch.float64)
    heads = list(range(agent.cfg.num_q))
    q = (
        torch.cat(
            [
                agent.model.Q_value(agent.model.encode(obs[i : i + CHUNK]), action[i : i + CHUNK], heads, "avg")
                for i in range(0, len(chosen), CHUNK)
            ]
        )
        .squeeze(-1)
        .double()
        .cpu()
    )
    summary = error_summary((q - g).numpy())
    return {
        "value_mae": summary["mae"],
        "value_bias": summary["bias"],
        # an offset shared by every start hides any change in how well Q ranks states: without it
        "value_centred_mae": summary["centred_mae"],
        "value_return_scale": float(g.abs().mean()),
        "value_starts": len(chosen),
    }
