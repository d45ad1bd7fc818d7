"""TD-MPC2's layers: Linear -> (Dropout) -> LayerNorm -> activation blocks, and SimNorm."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class SimNorm(nn.Module):
    """Simplicial normalisation: a softmax over consecutive groups of ``dim`` features."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[-1] % self.dim:
            raise ValueError(f"SimNorm groups of {self.dim} do not divide the feature size {x.shape[-1]}")
        shape = x.shape
        return F.softmax(x.view(*shape[:-1], -1, self.dim), dim=-1).view(shape)

    def extra_repr(self) -> str:
        return f"dim={self.dim}"


class NormedLinear(nn.Linear):
    """Linear layer followed by optional dropout, LayerNorm and an activation (Mish by default)."""

    def __init__(self, in_features: int, out_features: int, dropout: float = 0.0, act: nn.Module | None = None) -> None:
        super().__init__(in_features, out_features)
        self.ln = nn.LayerNorm(out_features)
        self.act = act if act is not None else nn.Mish()
        self.dropout = nn.Dropout(dropout) if dropout else None

    def forward(self, x: Tensor) -> Tensor:
        x = super().forward(x)
        if self.dropout is not None:
            x = self.dropout(x)
        return self.act(self.ln(x))


def mlp(
    in_dim: int, hidden: Sequence[int], out_dim: int, act: nn.Module | None = None, dropout: float = 0.0
) -> nn.Sequential:
    """Normalised hidden blocks (dropout on the first only); the output block is normalised and
    activated with ``act`` when given, a plain Linear otherwise."""
    dims = [in_dim, *hidden, out_dim]
    layers: list[nn.Module] = [
        NormedLinear(a, b, dropout=dropout if i == 0 else 0.0) for i, (a, b) in enumerate(zip(dims[:-2], dims[1:-1]))
    ]
    layers.append(NormedLinear(dims[-2], dims[-1], act=act) if act is not None else nn.Linear(dims[-2], dims[-1]))
    return nn.Sequential(*layers)


@torch.no_grad()
def trunc_normal_init(module: nn.Module) -> None:
    """TD-MPC2's initialisation: truncated normal (std 0.02) weights, zero biases, for every Linear."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            if m.bias is not None:
                m.bias.zero_()
