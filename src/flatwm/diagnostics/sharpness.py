"""Sharpness of a loss around the current parameters, by projected gradient ascent on a ball.

* first-order sharpness (the paper's R1): ``max_{||e|| <= rho} ||grad L(w + e)||^2``;
* zeroth-order sharpness: ``max_{||e|| <= rho} L(w + e) - L(w)``.

Both are lower bounds found by ascent from ``e = 0`` (whose first step, for the zeroth order, is
SAM's own perturbation) and from ``restarts - 1`` seeded random points on the sphere. The
parameters are displaced in place and restored bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from flatwm.diagnostics._params import (
    LossFn,
    ParamsLike,
    displaced,
    generator,
    gradient,
    norm,
    param_list,
    random_like,
)

Objective = Callable[[], tuple[float, list[Tensor]]]


def _check(rho: float, steps: int, restarts: int) -> None:
    if not (isinstance(rho, (int, float)) and math.isfinite(rho) and rho > 0):
        raise ValueError(f"rho must be a finite radius > 0, got {rho!r}")
    if not (isinstance(steps, int) and steps >= 1):
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    if not (isinstance(restarts, int) and restarts >= 1):
        raise ValueError(f"restarts must be an integer >= 1, got {restarts!r}")


def _on_sphere(vs: list[Tensor], rho: float) -> list[Tensor]:
    scale = rho / max(norm(vs), 1e-300)
    return [v * scale for v in vs]


def _maximise_on_ball(
    objective: Objective, params: Sequence[Tensor], rho: float, steps: int, restarts: int, seed: int
) -> float:
    gen = generator(seed)
    best = -math.inf
    for restart in range(restarts):
        e = [torch.zeros_like(p) for p in params] if restart == 0 else _on_sphere(random_like(params, gen), rho)
        for t in range(steps + 1):
            with displaced(params, e):
                value, direction = objective()
            best = max(best, value)
            if t == steps:
                break
            size = norm(direction)
            if size == 0.0:
                if t > 0 or norm(e) > 0:
                    break  # a stationary point of the objective
                e = _on_sphere(random_like(params, gen), rho)  # flat at w: leave along a random direction
                continue
            step = [ei + d * (rho / size) for ei, d in zip(e, direction)]
            e = step if norm(step) <= rho else _on_sphere(step, rho)
    return best


def first_order_sharpness(
    loss_fn: LossFn, params: ParamsLike, rho: float, steps: int = 20, restarts: int = 1, seed: int = 0
) -> float:
    """R1_rho = max over ``||e||_2 <= rho`` of ``||grad L(w + e)||_2^2`` (ascent on the squared norm)."""
    _check(rho, steps, restarts)
    ps = param_list(params)

    def objective() -> tuple[float, list[Tensor]]:
        _, grads = gradient(loss_fn, ps, create_graph=True)
        with torch.enable_grad():
            squared = sum((g * g).sum() for g in grads)
            # the value summed in float64, as squared_gradient_norm sums radius 0's, so that the two
            # differ only by the backward passes' own rounding
            value = float(sum((g.detach().double() ** 2).sum() for g in grads))
            if not squared.requires_grad:  # loss linear in params: constant gradient norm
                return value, [torch.zeros_like(p) for p in ps]
            ascent = torch.autograd.grad(squared, ps, allow_unused=True)
        return value, [torch.zeros_like(p) if a is None else a for p, a in zip(ps, ascent)]

    return _maximise_on_ball(objective, ps, rho, steps, restarts, seed)


def zeroth_order_sharpness(
    loss_fn: LossFn, params: ParamsLike, rho: float, steps: int = 20, restarts: int = 1, seed: int = 0
) -> float:
    """max over ``||e||_2 <= rho`` of ``L(w + e) - L(w)`` (>= 0, since ``e = 0`` is in the ball)."""
    _check(rho, steps, restarts)
    ps = param_list(params)
    with torch.no_grad():
        base = float(loss_fn())

    def objective() -> tuple[float, list[Tensor]]:
        loss, grads = gradient(loss_fn, ps)
        return float(loss.detach()), grads

    return _maximise_on_ball(objective, ps, rho, steps, restarts, seed) - base


def squared_gradient_norm(loss_fn: LossFn, params: ParamsLike) -> float:
    """R1 at radius 0: ``||grad L(w)||^2``."""
    _, grads = gradient(loss_fn, param_list(params))
    return float(sum((g.double() ** 2).sum() for g in grads))


def r1_by_radius(loss_fn: LossFn, params: ParamsLike, radii: Sequence[float], seed: int = 0) -> dict[str, float]:
    """R1 at each of ``radii`` (each once, in order), keyed as printed (``f"{rho:g}"``): at radius 0
    ``||grad L(w)||^2``, elsewhere :func:`first_order_sharpness`."""
    return {
        f"{rho:g}": squared_gradient_norm(loss_fn, params)
        if rho == 0
        else first_order_sharpness(loss_fn, params, rho, seed=seed)
        for rho in sorted(set(radii))
    }
