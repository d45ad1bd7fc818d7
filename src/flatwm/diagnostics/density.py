"""The eigenvalue density of a Hessian by stochastic Lanczos quadrature (Ghorbani et al., 2019).

Each probe runs ``steps`` Lanczos steps from a random unit vector; the Ritz values are the
quadrature nodes and the squared first components of their eigenvectors the weights. The
density is the average over probes of Gaussians of width ``sigma`` at the nodes.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from flatwm.diagnostics._params import LossFn, ParamsLike, flatten, generator, param_list, random_like
from flatwm.diagnostics.hessian import _tridiagonal, hvp_operator, lanczos


def hessian_spectrum_slq(
    loss_fn: LossFn, params: ParamsLike, steps: int = 80, probes: int = 4, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature nodes and weights, shape (probes, m); each probe's weights sum to 1."""
    if not (isinstance(steps, int) and steps >= 2 and isinstance(probes, int) and probes >= 1):
        raise ValueError(f"need steps >= 2 and probes >= 1, got steps={steps!r}, probes={probes!r}")
    ps = param_list(params)
    gen = generator(seed)
    matvec = hvp_operator(loss_fn, ps)
    nodes, weights = [], []
    for _ in range(probes):
        start = flatten(random_like(ps, gen))
        alpha, beta, _ = deque(lanczos(matvec, start, steps, gen), maxlen=1)[0]  # the last step's T
        theta, s = np.linalg.eigh(_tridiagonal(alpha, beta))
        nodes.append(theta)
        weights.append(s[0] ** 2)
    m = min(len(n) for n in nodes)
    return np.stack([n[:m] for n in nodes]), np.stack([w[:m] for w in weights])


def density(nodes: np.ndarray, weights: np.ndarray, grid: np.ndarray, sigma: float) -> np.ndarray:
    """The smoothed density on ``grid``: it integrates to 1 over a grid that covers the nodes."""
    if sigma <= 0:
        raise ValueError(f"sigma must be > 0, got {sigma!r}")
    gauss = np.exp(-((grid[None, None, :] - nodes[..., None]) ** 2) / (2 * sigma**2)) / (sigma * np.sqrt(2 * np.pi))
    return (weights[..., None] * gauss).sum(1).mean(0)
