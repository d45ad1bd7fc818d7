"""Curvature of a loss through Hessian-vector products: top eigenvalues (Lanczos) and trace (Hutchinson).

The loss is a zero-argument callable over live parameters, so the same code measures a toy MLP
and an agent's dynamics loss on a replay batch. Hessian-vector products use double backward.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from flatwm.diagnostics._params import (
    LossFn,
    ParamsLike,
    flatten,
    generator,
    gradient,
    param_list,
    random_like,
    unflatten,
)

Matvec = Callable[[Tensor], Tensor]


def hvp_operator(loss_fn: LossFn, params: Sequence[Tensor]) -> Matvec:
    """``v -> H v`` on flat vectors, for the Hessian of ``loss_fn()`` at the current parameters.

    The gradient graph is built once and reused by every product.
    """
    _, grads = gradient(loss_fn, params, create_graph=True)
    live = [(g, i) for i, g in enumerate(grads) if g.requires_grad]

    def matvec(v: Tensor) -> Tensor:
        if not live:  # the loss is at most linear in these parameters
            return torch.zeros_like(v)
        vs = unflatten(v, params)
        with torch.enable_grad():
            dot = sum((g * vs[i]).sum() for g, i in live)
            hv = torch.autograd.grad(dot, params, retain_graph=True, allow_unused=True)
        return flatten([torch.zeros_like(p) if h is None else h.detach() for p, h in zip(params, hv)])

    return matvec


def lanczos(
    matvec: Matvec, start: Tensor, max_steps: int, gen: torch.Generator
) -> Iterator[tuple[np.ndarray, np.ndarray, float]]:
    """Lanczos with full reorthogonalisation; after each step yields ``(alpha, beta, beta_next)``.

    ``alpha`` (m,) and ``beta`` (m-1,) define the tridiagonal ``T_m``; ``beta_next`` couples it to
    the next Lanczos vector, so ``beta_next * |s_m|`` bounds the residual of a Ritz pair. On an
    invariant subspace (breakdown) the recursion restarts from a random vector orthogonal to the
    ones so far, with a zero coupling, so running ``n`` steps recovers every eigenvalue.
    """
    n = start.numel()
    steps = min(max_steps, n)
    q = start / torch.linalg.vector_norm(start)
    basis: list[Tensor] = [q]
    alphas: list[float] = []
    betas: list[float] = []
    scale = 0.0
    tiny = 100 * torch.finfo(start.dtype).eps
    for j in range(steps):
        w = matvec(basis[j])
        alpha = float(torch.dot(w, basis[j]))
        alphas.append(alpha)
        q_mat = torch.stack(basis)
        for _ in range(2):  # twice is enough (Kahan-Parlett)
            w = w - q_mat.T @ (q_mat @ w)
        beta = float(torch.linalg.vector_norm(w))
        scale = max(scale, abs(alpha), beta)
        broke = beta <= tiny * max(scale, 1e-30)
        yield np.array(alphas), np.array(betas), 0.0 if broke else beta
        if j + 1 == steps:
            return
        if broke:
            w = flatten(random_like([start], gen)).to(start)
            for _ in range(2):
                w = w - q_mat.T @ (q_mat @ w)
            betas.append(0.0)
            basis.append(w / torch.linalg.vector_norm(w))
        else:
            betas.append(beta)
            basis.append(w / beta)


def _tridiagonal(alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
    return np.diag(alpha) + np.diag(beta, 1) + np.diag(beta, -1)


@dataclass(frozen=True)
class TopEigen:
    """Lanczos's top Ritz values (descending), each one's residual bound ``||H y - theta y||``, the
    Hessian-vector products it took, and whether every residual met the tolerance."""

    values: list[float]
    residuals: list[float]
    iterations: int
    converged: bool


def hessian_top_eigen(
    loss_fn: LossFn,
    params: ParamsLike,
    k: int = 1,
    max_iter: int = 100,
    tol: float = 1e-4,
    seed: int = 0,
) -> TopEigen:
    """The ``k`` largest *algebraic* eigenvalues of the Hessian of ``loss_fn()`` w.r.t. ``params``,
    with their convergence.

    Lanczos from a seeded random start, stopped when each of the top ``k`` Ritz values has a
    residual ``||H y - theta y|| <= tol * max|theta|`` (an eigenvalue lies within that residual), or
    after ``max_iter`` Hessian-vector products, or when the Krylov space is the whole space (exact).
    An eigenvalue of exact multiplicity m > 1 is seen once until the Krylov space is exhausted.
    Parameters are not modified.
    """
    ps = param_list(params)
    n = sum(p.numel() for p in ps)
    if not (isinstance(k, int) and 1 <= k <= n):
        raise ValueError(f"k must be an integer in [1, {n}] (the number of parameters), got {k!r}")
    if not (isinstance(max_iter, int) and max_iter >= k):
        raise ValueError(f"max_iter must be an integer >= k={k}, got {max_iter!r}")
    if not tol > 0:
        raise ValueError(f"tol must be > 0, got {tol!r}")
    gen = generator(seed)
    matvec = hvp_operator(loss_fn, ps)
    start = flatten(random_like(ps, gen))
    top, residual, converged, steps = np.zeros(0), np.zeros(0), False, 0
    for alpha, beta, beta_next in lanczos(matvec, start, max_iter, gen):
        steps = len(alpha)
        if steps < k:
            continue
        theta, s = np.linalg.eigh(_tridiagonal(alpha, beta))
        top = theta[::-1][:k]
        residual = beta_next * np.abs(s[-1, ::-1][:k])
        converged = bool(np.all(residual <= tol * max(np.abs(theta).max(), 1e-30)))
        if converged:
            break
    # the whole space spanned: the Ritz values are the eigenvalues
    converged = converged or steps == n
    return TopEigen([float(x) for x in top], [float(x) for x in residual], steps, converged)


def hessian_top_eigenvalues(
    loss_fn: LossFn,
    params: ParamsLike,
    k: int = 1,
    max_iter: int = 100,
    tol: float = 1e-4,
    seed: int = 0,
) -> list[float]:
    """The values of :func:`hessian_top_eigen`, in descending order."""
    return hessian_top_eigen(loss_fn, params, k, max_iter, tol, seed).values


def hessian_trace(loss_fn: LossFn, params: ParamsLike, probes: int = 100, seed: int = 0) -> float:
    """Hutchinson's estimate ``mean_i v_i^T H v_i`` with Rademacher probes (exact for diagonal H)."""
    if not (isinstance(probes, int) and probes >= 1):
        raise ValueError(f"probes must be an integer >= 1, got {probes!r}")
    ps = param_list(params)
    gen = generator(seed)
    matvec = hvp_operator(loss_fn, ps)
    total = 0.0
    for _ in range(probes):
        v = flatten(random_like(ps, gen, rademacher=True))
        total += float(torch.dot(v, matvec(v)))
    return total / probes
