"""Hessian spectra and sharpness against full Hessians and closed forms."""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor, nn
from torch.func import functional_call

from flatwm.diagnostics import (
    first_order_sharpness,
    hessian_top_eigen,
    hessian_top_eigenvalues,
    hessian_trace,
    zeroth_order_sharpness,
)


def tiny_mlp() -> tuple[nn.Module, callable]:
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 5), nn.Tanh(), nn.Linear(5, 2)).double()
    g = torch.Generator().manual_seed(1)
    x = torch.randn(32, 3, generator=g, dtype=torch.float64)
    y = torch.randn(32, 2, generator=g, dtype=torch.float64)

    def loss_fn() -> Tensor:
        return ((model(x) - y) ** 2).mean()

    return model, loss_fn, x, y


def full_hessian(model: nn.Module, x: Tensor, y: Tensor) -> Tensor:
    names = [k for k, _ in model.named_parameters()]
    shapes = [p.shape for p in model.parameters()]
    flat = torch.cat([p.detach().reshape(-1) for p in model.parameters()])

    def f(w: Tensor) -> Tensor:
        parts = torch.split(w, [math.prod(s) for s in shapes])
        params = {k: part.view(s) for k, part, s in zip(names, parts, shapes)}
        return ((functional_call(model, params, (x,)) - y) ** 2).mean()

    return torch.func.hessian(f)(flat)


def quadratic(eigenvalues: list[float], seed: int = 0) -> tuple[Tensor, Tensor, callable]:
    g = torch.Generator().manual_seed(seed)
    n = len(eigenvalues)
    q, _ = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=torch.float64))
    a = q @ torch.diag(torch.tensor(eigenvalues, dtype=torch.float64)) @ q.T
    a = (a + a.T) / 2
    w = torch.zeros(n, dtype=torch.float64, requires_grad=True)

    def loss_fn() -> Tensor:
        return 0.5 * w @ a @ w

    return a, w, loss_fn


@pytest.mark.parametrize("k", [1, 3])
def test_top_eigenvalues_of_tiny_mlp_match_full_hessian(k: int) -> None:
    model, loss_fn, x, y = tiny_mlp()
    exact = torch.linalg.eigvalsh(full_hessian(model, x, y)).flip(0)[:k]
    found = hessian_top_eigenvalues(loss_fn, model, k=k)
    assert len(found) == k and found == sorted(found, reverse=True)
    for f, e in zip(found, exact.tolist()):
        assert abs(f - e) <= 1e-4 * abs(e), (found, exact)


def test_the_residual_bound_holds_and_says_whether_lanczos_converged() -> None:
    a, w, loss_fn = quadratic(torch.linspace(0.1, 5.0, 60).tolist(), seed=3)
    vals, vecs = torch.linalg.eigh(a)
    done = hessian_top_eigen(loss_fn, [w], k=1, max_iter=60, tol=1e-8)
    assert done.converged and done.iterations < 60 and done.residuals[0] <= 1e-8 * 5.0
    assert abs(done.values[0] - float(vals[-1])) <= done.residuals[0] + 1e-12
    cut = hessian_top_eigen(loss_fn, [w], k=1, max_iter=4, tol=1e-8)
    assert not cut.converged and cut.iterations == 4
    # an eigenvalue lies within the residual of the Ritz value; for this spectrum the top one
    assert abs(cut.values[0] - float(vals[-1])) <= cut.residuals[0]
    assert hessian_top_eigenvalues(loss_fn, [w], k=1, max_iter=4, tol=1e-8) == cut.values


def test_top_eigenvalues_are_algebraic_not_largest_magnitude() -> None:
    rest = torch.linspace(-2.0, 0.5, 195).tolist()
    a, w, loss_fn = quadratic([-40.0, -25.0, 4.0, 3.0, 2.2] + rest)
    exact = torch.linalg.eigvalsh(a).flip(0)[:3].tolist()
    assert exact[0] == pytest.approx(4.0)
    found = hessian_top_eigenvalues(loss_fn, [w], k=3, max_iter=100)
    for f, e in zip(found, exact):
        assert abs(f - e) <= 1e-4 * abs(e), (found, exact)


def test_lanczos_recovers_the_whole_spectrum_with_restarts() -> None:
    # a repeated top eigenvalue is found twice once the Krylov space is exhausted
    a, w, loss_fn = quadratic([5.0, 5.0, 1.0, 1.0, -3.0, 0.5])
    found = hessian_top_eigenvalues(loss_fn, [w], k=6, max_iter=6, tol=1e-300)
    assert found == pytest.approx([5.0, 5.0, 1.0, 1.0, 0.5, -3.0], abs=1e-10)


def test_trace_is_exact_for_a_diagonal_hessian_and_unbiased_otherwise() -> None:
    w = torch.linspace(-1, 1, 50, dtype=torch.float64).requires_grad_(True)
    c = torch.linspace(0.5, 3, 50, dtype=torch.float64)

    def separable() -> Tensor:  # Hessian diag(c - sin(w))
        return (0.5 * c * w**2 + torch.sin(w)).sum()

    exact = float((c - torch.sin(w.detach())).sum())
    assert hessian_trace(separable, [w], probes=3) == pytest.approx(exact, rel=1e-12)

    model, loss_fn, x, y = tiny_mlp()
    h = full_hessian(model, x, y)
    probes = 400
    off_diagonal = h - torch.diag(torch.diag(h))
    std_error = math.sqrt(2 * float((off_diagonal**2).sum()) / probes)
    assert abs(hessian_trace(loss_fn, model, probes=probes) - float(torch.trace(h))) <= 4 * std_error


def test_first_order_sharpness_closed_form_on_quadratic() -> None:
    rho = 0.05
    for eigenvalues, top in (([3.0, 1.5, 1.0, 0.5, 0.2, 0.1], 3.0), ([-6.0, 2.0, 1.0, 0.3], -6.0)):
        _, w, loss_fn = quadratic(eigenvalues)
        r1 = first_order_sharpness(loss_fn, [w], rho)
        assert r1 == pytest.approx(rho**2 * top**2, rel=1e-3)


def test_zeroth_order_sharpness_closed_form_on_quadratic() -> None:
    rho = 0.1
    _, w, loss_fn = quadratic([-5.0, 2.0, 1.0, 0.5, -0.3])
    assert zeroth_order_sharpness(loss_fn, [w], rho) == pytest.approx(0.5 * rho**2 * 2.0, rel=1e-3)
    _, w, loss_fn = quadratic([-5.0, -1.0])  # a maximum at w: the best move is nowhere
    assert zeroth_order_sharpness(loss_fn, [w], rho) == 0.0


def test_sharpness_grows_with_radius_and_restarts_never_hurt() -> None:
    model, loss_fn, _, _ = tiny_mlp()
    small = first_order_sharpness(loss_fn, model, 0.01)
    large = first_order_sharpness(loss_fn, model, 0.1)
    assert large > small > 0
    assert first_order_sharpness(loss_fn, model, 0.1, restarts=3) >= large
    assert zeroth_order_sharpness(loss_fn, model, 0.1, restarts=3) >= zeroth_order_sharpness(loss_fn, model, 0.1) > 0


def test_diagnostics_leave_parameters_exactly_as_found() -> None:
    model, loss_fn, _, _ = tiny_mlp()
    before = [p.detach().clone() for p in model.parameters()]
    hessian_top_eigenvalues(loss_fn, model, k=2)
    hessian_trace(loss_fn, model, probes=5)
    first_order_sharpness(loss_fn, model, 0.1, restarts=2)
    zeroth_order_sharpness(loss_fn, model, 0.1, restarts=2)
    assert all(torch.equal(p, w) for p, w in zip(model.parameters(), before))
    assert all(p.grad is None for p in model.parameters())


def test_seeded_results_are_deterministic() -> None:
    model, loss_fn, _, _ = tiny_mlp()
    assert hessian_trace(loss_fn, model, probes=7, seed=3) == hessian_trace(loss_fn, model, probes=7, seed=3)
    assert first_order_sharpness(loss_fn, model, 0.1, restarts=2, seed=5) == first_order_sharpness(
        loss_fn, model, 0.1, restarts=2, seed=5
    )


def test_bad_input_is_named() -> None:
    model, loss_fn, _, _ = tiny_mlp()
    with pytest.raises(ValueError, match=r"k must be an integer in \[1, 32\].*0"):
        hessian_top_eigenvalues(loss_fn, model, k=0)
    with pytest.raises(ValueError, match="max_iter must be an integer >= k=3"):
        hessian_top_eigenvalues(loss_fn, model, k=3, max_iter=2)
    with pytest.raises(ValueError, match=r"rho must be a finite radius > 0, got -1"):
        first_order_sharpness(loss_fn, model, -1)
    with pytest.raises(ValueError, match="requires_grad=True"):
        hessian_trace(loss_fn, [torch.zeros(3)])
    with pytest.raises(ValueError, match="no parameters given"):
        hessian_trace(loss_fn, [])
    with pytest.raises(ValueError, match="scalar tensor"):
        hessian_trace(lambda: model[0].weight, model)


def test_slq_nodes_are_the_eigenvalues_when_lanczos_runs_to_completion() -> None:
    import numpy as np

    from flatwm.diagnostics.density import density, hessian_spectrum_slq

    eigenvalues = [-2.0, -0.5, 0.1, 0.7, 1.5, 3.0, 4.5, 8.0]
    _, w, loss_fn = quadratic(eigenvalues)
    nodes, weights = hessian_spectrum_slq(loss_fn, [w], steps=8, probes=3)
    assert nodes.shape == weights.shape == (3, 8)
    for probe in nodes:
        assert probe == pytest.approx(eigenvalues, abs=1e-8)
    assert weights.sum(1) == pytest.approx([1.0, 1.0, 1.0])
    grid = np.linspace(-5, 11, 4001)
    dens = density(nodes, weights, grid, sigma=0.1)
    assert float((dens * (grid[1] - grid[0])).sum()) == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(ValueError, match="sigma must be > 0"):
        density(nodes, weights, grid, 0.0)
