"""Discrete regression in symlog space with two-hot targets (DreamerV3, TD-MPC2)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def symlog(x: Tensor) -> Tensor:
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x: Tensor) -> Tensor:
    return torch.sign(x) * torch.expm1(torch.abs(x))


class TwoHot:
    """``num_bins`` evenly spaced bins over ``[vmin, vmax]`` in symlog space.

    ``encode`` maps scalars (shape ``(..., 1)``) to two-hot vectors, ``decode`` maps logits back to
    scalars (the expectation under their softmax, then symexp), and ``cross_entropy`` is the soft
    cross-entropy of logits against the two-hot encoding of targets (shape ``(..., 1)``).
    """

    def __init__(self, num_bins: int = 101, vmin: float = -10.0, vmax: float = 10.0) -> None:
        if num_bins < 2:
            raise ValueError(f"two-hot regression needs num_bins >= 2, got {num_bins}")
        if not vmin < vmax:
            raise ValueError(f"two-hot range needs vmin < vmax, got [{vmin}, {vmax}]")
        self.num_bins, self.vmin, self.vmax = num_bins, vmin, vmax
        self.bin_size = (vmax - vmin) / (num_bins - 1)

    def bins(self, like: Tensor) -> Tensor:
        return torch.linspace(self.vmin, self.vmax, self.num_bins, device=like.device, dtype=like.dtype)

    def encode(self, x: Tensor) -> Tensor:
        y = (symlog(x).clamp(self.vmin, self.vmax) - self.vmin) / self.bin_size
        low = y.floor().clamp(max=self.num_bins - 1)
        frac = y - low
        low = low.long()
        out = torch.zeros(*x.shape[:-1], self.num_bins, device=x.device, dtype=x.dtype)
        out.scatter_(-1, low, 1 - frac)
        # at vmax the upper weight is 0: clamp its index instead of wrapping around
        return out.scatter_add(-1, (low + 1).clamp(max=self.num_bins - 1), frac)

    def decode(self, logits: Tensor) -> Tensor:
        return symexp((F.softmax(logits, dim=-1) * self.bins(logits)).sum(-1, keepdim=True))

    def cross_entropy(self, logits: Tensor, target: Tensor) -> Tensor:
        return -(self.encode(target) * F.log_softmax(logits, dim=-1)).sum(-1, keepdim=True)
