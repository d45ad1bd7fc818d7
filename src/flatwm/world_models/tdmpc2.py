"""TD-MPC2's implicit world model (Hansen et al., 2024), single-task, state observations.

Components, as in the official implementation: a state encoder to a SimNorm latent, latent
dynamics (SimNorm output), a reward head and an ensemble of Q-heads (dropout in their first
layer) predicting two-hot logits, an optional termination head, and a tanh-squashed Gaussian
policy prior. Target Q-heads are an EMA copy (not learnable, not counted).

Every verb takes an optional ``params`` mapping that replaces that component's weights through
``torch.func.functional_call``: that is how SAM re-evaluates one loss term at perturbed weights
without writing into the live ones.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.func import functional_call

from flatwm.nn import SimNorm, TwoHot, mlp, shared_rows_first, trunc_normal_init

Params = Mapping[str, Tensor] | None

MODEL_SIZES: dict[int, dict[str, int]] = {
    # the official presets (parameters in millions); num_q defaults to 5
    1: {"enc_dim": 256, "mlp_dim": 384, "latent_dim": 128, "num_enc_layers": 2, "num_q": 2},
    5: {"enc_dim": 256, "mlp_dim": 512, "latent_dim": 512, "num_enc_layers": 2, "num_q": 5},
    19: {"enc_dim": 1024, "mlp_dim": 1024, "latent_dim": 768, "num_enc_layers": 3, "num_q": 5},
    48: {"enc_dim": 1792, "mlp_dim": 1792, "latent_dim": 768, "num_enc_layers": 4, "num_q": 5},
    317: {"enc_dim": 4096, "mlp_dim": 4096, "latent_dim": 1376, "num_enc_layers": 5, "num_q": 8},
}

COMPONENTS = ("encoder", "dynamics", "reward", "termination", "pi", "Qs")


@dataclass(frozen=True)
class WorldModelDims:
    obs_dim: int
    action_dim: int
    latent_dim: int = 512
    enc_dim: int = 256
    num_enc_layers: int = 2
    mlp_dim: int = 512
    num_q: int = 5
    num_bins: int = 101
    vmin: float = -10.0
    vmax: float = 10.0
    simnorm_dim: int = 8
    dropout: float = 0.01
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    episodic: bool = False


def _call(module: nn.Module, params: Params, *args: Tensor) -> Tensor:
    return module(*args) if params is None else functional_call(module, dict(params), args)


class QEnsemble(nn.Module):
    """``num_q`` independent Q-heads; ``forward`` evaluates only the heads asked for."""

    def __init__(self, heads: Sequence[nn.Module]) -> None:
        super().__init__()
        self.heads = nn.ModuleList(heads)

    def __len__(self) -> int:
        return len(self.heads)

    def forward(self, x: Tensor, idx: Sequence[int] | None = None, params: Params = None) -> Tensor:
        chosen = range(len(self.heads)) if idx is None else idx
        if params is None:
            return torch.stack([self.heads[i](x) for i in chosen])
        outs = []
        for i in chosen:
            prefix = f"heads.{i}."
            own = {k[len(prefix) :]: v for k, v in params.items() if k.startswith(prefix)}
            outs.append(_call(self.heads[i], own or None, x))
        return torch.stack(outs)

    def of_fixed_latent(self, z: Tensor, a: Tensor, idx: Sequence[int]) -> Tensor:
        """The heads ``idx`` at ``[z, a]`` where only ``a`` takes a gradient (the policy update's
        detached heads on detached latents): z's share of the first layer is formed outside the
        graph, so the backward forms dL/da alone rather than dL/d[z, a] and discarding dL/dz."""
        latent = z.shape[-1]
        outs = []
        for i in idx:
            first, rest = self.heads[i][0], self.heads[i][1:]
            with torch.no_grad():
                fixed = F.linear(z, first.weight[:, :latent], first.bias)
            h = torch.addmm(
                fixed.reshape(-1, fixed.shape[-1]), a.reshape(-1, a.shape[-1]), first.weight[:, latent:].t()
            )
            outs.append(rest(first.normalise(h.view(fixed.shape))))
        return torch.stack(outs)


class TDMPC2WorldModel(nn.Module):
    def __init__(self, dims: WorldModelDims) -> None:
        super().__init__()
        self.dims = d = dims
        za = d.latent_dim + d.action_dim
        self.encoder = mlp(
            d.obs_dim, [d.enc_dim] * max(d.num_enc_layers - 1, 1), d.latent_dim, act=SimNorm(d.simnorm_dim)
        )
        self.dynamics = mlp(za, [d.mlp_dim, d.mlp_dim], d.latent_dim, act=SimNorm(d.simnorm_dim))
        self.reward_head = mlp(za, [d.mlp_dim, d.mlp_dim], d.num_bins)
        self.termination_head = mlp(d.latent_dim, [d.mlp_dim, d.mlp_dim], 1) if d.episodic else None
        self.pi_head = mlp(d.latent_dim, [d.mlp_dim, d.mlp_dim], 2 * d.action_dim)
        self.Qs = QEnsemble([mlp(za, [d.mlp_dim, d.mlp_dim], d.num_bins, dropout=d.dropout) for _ in range(d.num_q)])
        trunc_normal_init(self)
        with torch.no_grad():  # zero-initialised output layers, as official: predictions start at 0
            self.reward_head[-1].weight.zero_()
            for head in self.Qs.heads:
                head[-1].weight.zero_()
        self.target_Qs = copy.deepcopy(self.Qs).requires_grad_(False)
        self.two_hot = TwoHot(d.num_bins, d.vmin, d.vmax)
        self._listed: tuple[list[nn.Module], list[nn.Module]] | None = None  # see train()

    def component(self, name: str) -> nn.Module:
        modules = {
            "encoder": self.encoder,
            "dynamics": self.dynamics,
            "reward": self.reward_head,
            "termination": self.termination_head,
            "pi": self.pi_head,
            "Qs": self.Qs,
        }
        if name not in modules:
            raise KeyError(f"unknown world-model component {name!r}; components are {list(modules)}")
        module = modules[name]
        if module is None:
            raise KeyError(f"component {name!r} exists only for episodic tasks (episodic=true)")
        return module

    def parameter_counts(self) -> dict[str, int]:
        """Learnable parameters per component and in total (target Q-heads excluded)."""
        counts = {
            name: sum(p.numel() for p in self.component(name).parameters())
            for name in COMPONENTS
            if not (name == "termination" and self.termination_head is None)
        }
        counts["total"] = sum(p.numel() for p in self.parameters() if p.requires_grad)
        return counts

    def train(self, mode: bool = True) -> TDMPC2WorldModel:
        # every update switches train -> eval: walking the module tree each time cost about 5 ms
        # per update at the tests' tiny sizes, so the modules are listed once (the tree is fixed)
        if self._listed is None:
            targets = set(self.target_Qs.modules())
            self._listed = ([m for m in self.modules() if m not in targets], list(targets))
        live, targets = self._listed
        for module in live:
            module.training = mode
        for module in targets:
            module.training = False  # no dropout in the targets
        return self

    @torch.no_grad()
    def soft_update_target_Q(self, tau: float) -> None:
        for target, live in zip(self.target_Qs.parameters(), self.Qs.parameters()):
            target.lerp_(live, tau)

    # ---- the verbs ------------------------------------------------------------------------

    def encode(self, obs: Tensor, params: Params = None) -> Tensor:
        return _call(self.encoder, params, obs)

    def next(self, z: Tensor, a: Tensor, params: Params = None) -> Tensor:
        """The next latent; ``z`` may be one row (1, L) for all of ``a``'s rows (planning)."""
        return self._of_latent_action(self.dynamics, params, z, a)

    def reward(self, z: Tensor, a: Tensor, params: Params = None) -> Tensor:
        """Two-hot logits of the one-step reward; ``z`` may be one row (1, L), as in :meth:`next`."""
        return self._of_latent_action(self.reward_head, params, z, a)

    def _of_latent_action(self, net: nn.Sequential, params: Params, z: Tensor, a: Tensor) -> Tensor:
        if z.dim() == 2 and z.shape[0] == 1 and a.dim() == 2 and a.shape[0] != 1:
            if params is None:
                return shared_rows_first(net, z, a)
            z = z.expand(a.shape[0], -1)
        return _call(net, params, torch.cat([z, a], -1))

    def termination(self, z: Tensor, params: Params = None) -> Tensor:
        """Logits of the termination probability (episodic tasks only)."""
        if self.termination_head is None:
            raise RuntimeError("termination head requested on a non-episodic world model")
        return _call(self.termination_head, params, z)

    def pi(self, z: Tensor, eps: Tensor | None = None, params: Params = None) -> tuple[Tensor, dict[str, Tensor]]:
        """A squashed Gaussian action (reparameterised with ``eps``, drawn if not given) and stats.

        ``info`` holds the squashed ``mean``, ``log_std``, the ``entropy`` estimate and the
        ``scaled_entropy`` (entropy times the action dimension), as the official policy prior.
        """
        d = self.dims
        mean, raw_log_std = _call(self.pi_head, params, z).chunk(2, dim=-1)
        log_std = d.log_std_min + 0.5 * (d.log_std_max - d.log_std_min) * (torch.tanh(raw_log_std) + 1)
        if eps is None:
            eps = torch.randn_like(mean)
        gaussian = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        action = torch.tanh(mean + eps * log_std.exp())
        log_prob = gaussian - torch.log(torch.relu(1 - action.pow(2)) + 1e-6).sum(-1, keepdim=True)
        # The official entropy scale: (Gaussian log-prob * action_dim) / squashed log-prob, not detached.
        entropy_scale = gaussian * d.action_dim / (log_prob + 1e-8)
        info = {
            "mean": torch.tanh(mean),
            "log_std": log_std,
            "entropy": -log_prob,
            "scaled_entropy": -log_prob * entropy_scale,
        }
        return action, info

    def Q(
        self,
        z: Tensor,
        a: Tensor,
        heads: Sequence[int] | None = None,
        target: bool = False,
        detach: bool = False,
        params: Params = None,
    ) -> Tensor:
        """Two-hot logits of the chosen Q-heads (all when ``heads`` is None), stacked on dim 0.

        ``target`` uses the EMA heads; ``detach`` uses the live weights without letting gradients
        into them (for the policy update).
        """
        if target:
            return self.target_Qs(torch.cat([z, a], -1), heads)
        if detach:
            # as official (track_q_grad): the live heads with their weights' gradients switched off
            # while the graph is built, cheaper than a functional call on detached copies
            flags = [(p, p.requires_grad) for p in self.Qs.parameters()]
            try:
                for p, _ in flags:
                    p.requires_grad_(False)
                if not z.requires_grad:
                    return self.Qs.of_fixed_latent(z, a, range(len(self.Qs)) if heads is None else heads)
                return self.Qs(torch.cat([z, a], -1), heads)
            finally:
                for p, flag in flags:
                    p.requires_grad_(flag)
        return self.Qs(torch.cat([z, a], -1), heads, params)

    def Q_value(self, z: Tensor, a: Tensor, heads: Sequence[int], reduce: str, **kwargs: bool) -> Tensor:
        """Scalar values of two heads combined by ``reduce`` ('min' or 'avg')."""
        values = self.two_hot.decode(self.Q(z, a, heads, **kwargs))
        if reduce == "min":
            return values.min(0).values
        if reduce == "avg":
            return values.mean(0)
        raise ValueError(f"reduce must be 'min' or 'avg', got {reduce!r}")
