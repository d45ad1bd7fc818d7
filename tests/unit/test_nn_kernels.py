"""The CPU formulations of Mish, SimNorm and dropout against ATen's definitions (float64 where exact)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from flatwm.nn import Dropout, Mish, SimNorm, dropout, mish, simnorm

# the extremes: where exp underflows, the zero of Mish's derivative, the clamp at 20, fp32 exp overflow
EDGES = [-1e4, -100.0, -50.0, -20.0, -5.0, -1.1924, -1e-3, 0.0, 1e-3, 5.0, 19.99, 20.0, 20.01, 44.0, 88.0, 89.0, 1e4]


def _inputs(dtype: torch.dtype) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return torch.cat(
        [torch.randn(20_000, generator=g, dtype=torch.float64) * 6, torch.tensor(EDGES, dtype=torch.float64)]
    ).to(dtype)


def test_mish_float64_equals_aten_to_rounding() -> None:
    x = _inputs(torch.float64).requires_grad_()
    ours, ref = mish(x), F.mish(x)
    torch.testing.assert_close(ours, ref, rtol=1e-13, atol=1e-300)
    (g_ours,) = torch.autograd.grad(ours.sum(), x)
    (g_ref,) = torch.autograd.grad(ref.sum(), x)
    torch.testing.assert_close(g_ours, g_ref, rtol=1e-12, atol=1e-14)


def test_mish_float32_as_close_to_float64_as_aten_float32() -> None:
    """fp32 rounding: no worse than ATen's own fp32 Mish, in value and gradient, against float64."""
    x64 = _inputs(torch.float64).requires_grad_()
    x32 = x64.detach().float().requires_grad_()
    ref = F.mish(x64)
    (g_ref,) = torch.autograd.grad(ref.sum(), x64)
    scale = ref.detach().abs().clamp(min=1e-3)  # relative error, absolute near 0 and where fp32 underflows
    errors = {}
    for fn in (mish, F.mish):
        y = fn(x32)
        (g,) = torch.autograd.grad(y.sum(), x32)
        assert torch.isfinite(y).all() and torch.isfinite(g).all()
        errors[fn] = (((y.double() - ref) / scale).abs().max().item(), (g.double() - g_ref).abs().max().item())
    (value, grad), (aten_value, aten_grad) = errors[mish], errors[F.mish]
    assert value < max(1e-6, 1.5 * aten_value) and grad < max(1e-6, 1.5 * aten_grad), errors


def test_mish_second_derivative_matches_aten() -> None:
    """Hessian-vector products (diagnostics) differentiate through Mish's backward."""
    x = torch.randn(40, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradgradcheck(mish, (x,))
    v = torch.randn_like(x)
    (g1,) = torch.autograd.grad(mish(x).pow(2).sum(), x, create_graph=True)
    (h1,) = torch.autograd.grad(g1, x, v)
    (g2,) = torch.autograd.grad(F.mish(x).pow(2).sum(), x, create_graph=True)
    (h2,) = torch.autograd.grad(g2, x, v)
    torch.testing.assert_close(h1, h2, rtol=1e-11, atol=1e-12)


def test_mish_without_grad_and_module() -> None:
    x = _inputs(torch.float32)
    with torch.no_grad():
        torch.testing.assert_close(Mish()(x), mish(x.requires_grad_()), rtol=0, atol=0)
    assert not list(Mish().parameters())


@pytest.mark.parametrize("shape", [(7, 64), (3, 5, 128), (512,)])
def test_simnorm_equals_grouped_softmax(shape: tuple[int, ...]) -> None:
    x = (torch.randn(*shape, dtype=torch.float64) * 4).requires_grad_()
    ref = F.softmax(x.view(*shape[:-1], -1, 8), dim=-1).view(shape)
    ours = simnorm(x, 8)
    torch.testing.assert_close(ours, ref, rtol=1e-14, atol=1e-16)
    v = torch.randn_like(x)
    (g_ours,) = torch.autograd.grad(ours, x, v)
    (g_ref,) = torch.autograd.grad(ref, x, v)
    torch.testing.assert_close(g_ours, g_ref, rtol=1e-12, atol=1e-14)
    x32 = x.detach().float()
    torch.testing.assert_close(SimNorm(8)(x32).double(), ref.detach(), rtol=0, atol=1e-6)


def test_simnorm_keeps_a_non_contiguous_input() -> None:
    x = torch.randn(16, 6)[:, :4].repeat(1, 4)  # (16, 16), built from a strided slice
    xt = torch.randn(16, 32).t()  # non-contiguous (32, 16)
    for t in (x, xt):
        torch.testing.assert_close(simnorm(t, 8), F.softmax(t.reshape(*t.shape[:-1], -1, 8), -1).reshape(t.shape))


@pytest.mark.parametrize("p", [0.01, 0.1, 0.5])
def test_dropout_zeroes_independently_at_rate_p(p: float) -> None:
    """Against the Bernoulli(p) law, on a million elements: the zeroed fraction, the fraction of
    adjacent pairs both zeroed (p^2 if independent), the survivors' scale; each within 6 standard
    errors (seeded, so the test is deterministic)."""
    torch.manual_seed(0)
    n = 1_000_000
    x = torch.ones(n)
    zeroed = dropout(x, p) == 0
    rate = zeroed.double().mean().item()
    assert abs(rate - p) < 6 * math.sqrt(p * (1 - p) / n), rate
    pairs = (zeroed[1:] & zeroed[:-1]).double().mean().item()
    assert abs(pairs - p * p) < 6 * math.sqrt(p * p * (1 - p * p) / n) + 1e-12, pairs
    runs = zeroed.view(1000, 1000).double().mean(1)  # no drift along the tensor
    assert abs(runs[:500].mean().item() - runs[500:].mean().item()) < 6 * math.sqrt(2 * p * (1 - p) / (n / 2))
    out = dropout(x, p)
    assert torch.all((out == 0) | (out == torch.tensor(1 / (1 - p)))), "survivors are scaled by 1 / (1 - p)"


def test_dropout_gradient_is_its_mask_and_second_order_flows() -> None:
    """The gradient is the mask times 1/(1-p), exactly as F.dropout's with that mask; Hessian-vector
    products (SAM with the Q-heads, lambda_max) differentiate through it again."""
    torch.manual_seed(1)
    x = torch.randn(64, 96, dtype=torch.float64, requires_grad=True)
    y = dropout(x, 0.2)
    mask = (y != 0).double()
    torch.testing.assert_close(y, x.detach() * (1 / 0.8) * mask, rtol=0, atol=0)
    (g,) = torch.autograd.grad((y * y).sum(), x, create_graph=True)
    torch.testing.assert_close(g, 2 * x.detach() * mask / 0.64, rtol=1e-15, atol=0)
    (h,) = torch.autograd.grad(g.sum(), x)
    torch.testing.assert_close(h, 2 * mask / 0.64, rtol=1e-15, atol=0)


def test_dropout_edges_modes_and_replay() -> None:
    x = torch.randn(3, 5, 7)
    assert dropout(x, 0.0) is x and dropout(x, 0.3, training=False) is x
    assert torch.equal(dropout(x, 1.0), torch.zeros_like(x))
    strided = x.transpose(0, 2)  # not contiguous: ATen's dropout, same law
    assert dropout(strided, 0.5).shape == strided.shape
    module = Dropout(0.3)
    assert module.eval()(x) is x and "p=0.3" in repr(module)
    state = torch.get_rng_state()
    first = module.train()(x)
    torch.set_rng_state(state)  # the masks are drawn from the default generator: replaying it replays them
    assert torch.equal(module(x), first)
    with pytest.raises(ValueError, match="1.5"):
        Dropout(1.5)
