"""Helpers shared by the diagnostics: parameter lists, flat vectors, exact displacement."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager

import torch
from torch import Tensor, nn

from flatwm.optim.sam import global_norm

ParamsLike = nn.Module | Mapping[str, Tensor] | Iterable[Tensor]
LossFn = Callable[[], Tensor]


def param_list(params: ParamsLike) -> list[Tensor]:
    """The trainable tensors of a module, a name->tensor mapping or an iterable of tensors."""
    if isinstance(params, nn.Module):
        found = [p for p in params.parameters() if p.requires_grad]
    elif isinstance(params, Mapping):
        found = list(params.values())
    else:
        found = list(params)
    if not found:
        raise ValueError("no parameters given: pass a module, a {name: tensor} mapping or a list of tensors")
    for i, p in enumerate(found):
        if not isinstance(p, Tensor) or not p.is_floating_point() or not p.requires_grad:
            raise ValueError(
                f"parameter {i} must be a floating-point tensor with requires_grad=True, got "
                f"{type(p).__name__} {getattr(p, 'dtype', '')} requires_grad={getattr(p, 'requires_grad', None)}"
            )
    return found


def gradient(loss_fn: LossFn, params: Sequence[Tensor], create_graph: bool = False) -> tuple[Tensor, list[Tensor]]:
    """``loss_fn()`` and its gradient w.r.t. ``params`` (zeros where the loss does not depend on one)."""
    with torch.enable_grad():
        loss = loss_fn()
        if not isinstance(loss, Tensor) or loss.ndim != 0:
            raise ValueError(f"loss_fn must return a scalar tensor, got {loss!r:.80}")
        grads = torch.autograd.grad(loss, params, create_graph=create_graph, allow_unused=True)
    return loss, [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)]


def flatten(tensors: Sequence[Tensor]) -> Tensor:
    return torch.cat([t.reshape(-1) for t in tensors])


def unflatten(flat: Tensor, like: Sequence[Tensor]) -> list[Tensor]:
    parts = torch.split(flat, [p.numel() for p in like])
    return [part.view_as(p) for part, p in zip(parts, like)]


def norm(tensors: Sequence[Tensor]) -> float:
    return float(global_norm([t.double() for t in tensors]))


def generator(seed: int) -> torch.Generator:
    """A CPU generator: draws are made on the CPU in float64 and then cast, so they match on any device."""
    return torch.Generator().manual_seed(seed)


def random_like(params: Sequence[Tensor], gen: torch.Generator, rademacher: bool = False) -> list[Tensor]:
    out = []
    for p in params:
        if rademacher:
            draw = torch.randint(0, 2, p.shape, generator=gen, dtype=torch.float64).mul_(2).sub_(1)
        else:
            draw = torch.randn(p.shape, generator=gen, dtype=torch.float64)
        out.append(draw.to(device=p.device, dtype=p.dtype))
    return out


@contextmanager
def displaced(params: Sequence[Tensor], e: Sequence[Tensor]) -> Iterator[None]:
    """Run the body at ``w + e`` (in place), then put back the exact original values."""
    saved = [p.detach().clone() for p in params]
    try:
        with torch.no_grad():
            for p, d in zip(params, e):
                p.add_(d)
        yield
    finally:
        with torch.no_grad():
            for p, w in zip(params, saved):
                p.copy_(w)
