"""The float32 CPU path -- the fused kernels, as users run them -- against independent oracles:
float64 eager, finite differences, and the official TD-MPC2's golden values.

Every comparison is normwise, ``||a - ref|| / ||ref||``, against a bound built from float32's unit
roundoff u = 2^-24 rather than tuned to one CPU: a sum of n rounded terms is off by about
sqrt(n) u relative to its size (the probabilistic bound of Higham and Mary, 2019, for independent
rounding errors), and each layer a value passes through adds its own. So a computation of
``depth`` layers whose sums run over ``width`` terms gets ``C depth sqrt(width) u`` with C = 8 for
the conditioning of the layer norms and softmaxes on the way. (Measured on an AVX-512 AMD EPYC,
the errors sit 10-500x below these bounds, at 1e-7 to 9e-7; the fault these tests were written
for, a double backward through shared weights that took total derivatives for partial ones, was
off by 1e-1 to 7.) Finite differences are taken in float64, where
their own error (h^2 and u64 / h) is below 1e-8.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import Tensor
from torch.func import grad, jacrev, jvp, vmap

from flatwm.agents.tdmpc2 import TDMPC2Agent, TDMPC2Config
from flatwm.config import build
from flatwm.diagnostics._params import flatten, gradient, param_list
from flatwm.diagnostics.hessian import hessian_top_eigenvalues, hvp_operator
from flatwm.diagnostics.sharpness import first_order_sharpness
from flatwm.nn import NormedLinear, SimNorm, cpu_kernels
from flatwm.world_models.tdmpc2 import TDMPC2WorldModel, WorldModelDims

U32 = 2.0**-24


def f32_bound(depth: int, width: int) -> float:
    """The normwise relative error allowed a float32 result of ``depth`` layers of ``width``-term sums."""
    return 8 * depth * math.sqrt(width) * U32


def rel(a: Tensor, ref: Tensor) -> float:
    a, ref = a.detach().double(), ref.detach().double()
    return float((a - ref).norm() / ref.norm())


@pytest.fixture
def fused_calls(monkeypatch: pytest.MonkeyPatch) -> dict[str, int]:
    """How often the C forward and the torch-op vector-Jacobian product of the block ran."""
    counts = {"forward": 0, "vjp": 0}
    forward, vjp = cpu_kernels._forward, cpu_kernels.layer_norm_act_vjp

    def counted_forward(*args: Any, **kwargs: Any) -> Any:
        counts["forward"] += 1
        return forward(*args, **kwargs)

    def counted_vjp(*args: Any, **kwargs: Any) -> Any:
        counts["vjp"] += 1
        return vjp(*args, **kwargs)

    monkeypatch.setattr(cpu_kernels, "_forward", counted_forward)
    monkeypatch.setattr(cpu_kernels, "layer_norm_act_vjp", counted_vjp)
    return counts


# ---- one block, its weights shared by the steps of a rollout ---------------------------------

WIDTH = 64


def shared_block(act: str, dtype: torch.dtype = torch.float32) -> NormedLinear:
    torch.manual_seed(0)
    layer = NormedLinear(WIDTH, WIDTH, act=SimNorm(8) if act == "simnorm" else None)
    with torch.no_grad():  # LayerNorm and Linear biases away from their initial 1 / 0
        for p in (layer.ln.weight, layer.ln.bias, layer.bias):
            p.add_(0.3 * torch.randn_like(p))
    return layer.to(dtype)


def rollout_loss(layer: NormedLinear, x: Tensor, horizon: int) -> Tensor:
    h, total = x, x.new_zeros(())
    for _ in range(horizon):
        h = layer(h)
        total = total + (h - 0.1).square().mean()
    return total


def _inputs(dtype: torch.dtype) -> Tensor:
    return torch.randn(16, WIDTH, generator=torch.Generator().manual_seed(1), dtype=torch.float64).to(dtype)


@pytest.mark.parametrize("act", ["mish", "simnorm"])
@pytest.mark.parametrize("horizon", [1, 2, 5, 10])
def test_gradients_with_and_without_create_graph_through_shared_weights(
    kernel: object, fused_calls: dict[str, int], act: str, horizon: int
) -> None:
    layer, ref = shared_block(act), shared_block(act, torch.float64)
    ps, ref_ps = list(layer.parameters()), list(ref.parameters())
    plain = torch.autograd.grad(rollout_loss(layer, _inputs(torch.float32), horizon), ps)
    assert fused_calls["forward"] == horizon and fused_calls["vjp"] == 0  # the C backward
    curved = torch.autograd.grad(rollout_loss(layer, _inputs(torch.float32), horizon), ps, create_graph=True)
    # one vector-Jacobian product per use of the block: the cost is linear in the horizon
    assert fused_calls["forward"] == 2 * horizon and fused_calls["vjp"] == horizon
    want = torch.autograd.grad(rollout_loss(ref, _inputs(torch.float64), horizon), ref_ps)
    bound = f32_bound(2 * horizon, WIDTH)
    for name, a, c, w in zip(("weight", "bias", "ln.weight", "ln.bias"), plain, curved, want):
        assert rel(a, w) < bound, (name, rel(a, w), bound)
        assert rel(c, w) < bound, (name, rel(c, w), bound)


def _hvp(layer: NormedLinear, x: Tensor, horizon: int, v: list[Tensor]) -> list[Tensor]:
    ps = list(layer.parameters())
    g = torch.autograd.grad(rollout_loss(layer, x, horizon), ps, create_graph=True)
    return list(torch.autograd.grad(sum((gi * vi).sum() for gi, vi in zip(g, v)), ps))


@pytest.mark.parametrize("act", ["mish", "simnorm"])
@pytest.mark.parametrize("horizon", [1, 3, 10])
def test_hessian_vector_products_through_shared_weights(
    kernel: object, fused_calls: dict[str, int], act: str, horizon: int
) -> None:
    layer, ref = shared_block(act), shared_block(act, torch.float64)
    g = torch.Generator().manual_seed(2)
    v64 = [torch.randn(p.shape, generator=g, dtype=torch.float64) for p in ref.parameters()]
    got = _hvp(layer, _inputs(torch.float32), horizon, [t.float() for t in v64])
    assert fused_calls["vjp"] == horizon
    want = _hvp(ref, _inputs(torch.float64), horizon, v64)
    assert rel(flatten(got), flatten(want)) < f32_bound(3 * horizon, WIDTH), rel(flatten(got), flatten(want))
    # the float64 oracle itself against central differences of its gradient
    h, ps = 1e-5, list(ref.parameters())
    grads = []
    for sign in (1.0, -1.0):
        with torch.no_grad():
            for p, d in zip(ps, v64):
                p.add_(sign * h * d)
        grads.append(torch.autograd.grad(rollout_loss(ref, _inputs(torch.float64), horizon), ps))
        with torch.no_grad():
            for p, d in zip(ps, v64):
                p.sub_(sign * h * d)
    fd = [(a - b) / (2 * h) for a, b in zip(*grads)]
    assert rel(flatten(want), flatten(fd)) < 1e-7


# ---- torch.func through every TD-MPC2 layer ----------------------------------------------------

DIMS = WorldModelDims(obs_dim=7, action_dim=3, latent_dim=32, enc_dim=48, mlp_dim=48, num_q=2, dropout=0.0)


def _models() -> tuple[TDMPC2WorldModel, TDMPC2WorldModel]:
    torch.manual_seed(0)
    model = TDMPC2WorldModel(DIMS)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model, copy.deepcopy(model).double()


def _verbs(model: TDMPC2WorldModel) -> dict[str, Callable[[dict[str, Tensor], Tensor, Tensor], Tensor]]:
    """Each verb as a function of (its component's parameters, an observation, an action)."""
    fixed_eps = torch.linspace(-1, 1, DIMS.action_dim, dtype=next(model.parameters()).dtype)

    def z_of(obs: Tensor) -> Tensor:
        return model.encode(obs).detach()

    return {
        "encoder": lambda p, o, a: model.encode(o, p),
        "dynamics": lambda p, o, a: model.next(z_of(o), a, p),
        "reward": lambda p, o, a: model.reward(z_of(o), a, p),
        "pi": lambda p, o, a: model.pi(z_of(o), fixed_eps.expand_as(a), p)[0],
        "Qs": lambda p, o, a: model.Q(z_of(o), a, params=p),
    }


def _component_params(model: TDMPC2WorldModel, name: str) -> dict[str, Tensor]:
    return {k: v.detach() for k, v in model.component(name).named_parameters()}


@pytest.mark.parametrize("kernels", ["on", "off"])
@pytest.mark.parametrize("verb", ["encoder", "dynamics", "reward", "pi", "Qs"])
def test_torch_func_transforms_through_every_tdmpc2_layer(
    kernels: str, verb: str, monkeypatch: pytest.MonkeyPatch, fused_calls: dict[str, int]
) -> None:
    if kernels == "on" and cpu_kernels.library() is None:
        pytest.skip("the fused kernel is switched off (FLATWM_CPU_KERNELS) or could not be built")
    monkeypatch.setattr(cpu_kernels, "_enabled", kernels == "on")
    model, ref = _models()
    out, out64 = _verbs(model)[verb], _verbs(ref)[verb]

    def f(q: dict[str, Tensor], o: Tensor, a: Tensor) -> Tensor:  # a scalar, for grad
        return out(q, o, a).square().sum()

    def f64(q: dict[str, Tensor], o: Tensor, a: Tensor) -> Tensor:
        return out64(q, o, a).square().sum()

    p, p64 = _component_params(model, verb), _component_params(ref, verb)
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(5, DIMS.obs_dim, generator=g, dtype=torch.float64)
    act = torch.rand(5, DIMS.action_dim, generator=g, dtype=torch.float64) * 2 - 1
    o32, a32 = obs.float(), act.float()
    bound = f32_bound(12, DIMS.mlp_dim)

    def close(got: Any, want: Any, what: str) -> None:
        for a, w in zip(torch.utils._pytree.tree_leaves(got), torch.utils._pytree.tree_leaves(want)):
            assert rel(a, w) < bound, (what, rel(a, w), bound)

    close(grad(f)(p, o32, a32), grad(f64)(p64, obs, act), "grad")
    # per-sample gradients
    per = vmap(grad(f), in_dims=(None, 0, 0))(p, o32[:, None], a32[:, None])
    close(per, vmap(grad(f64), in_dims=(None, 0, 0))(p64, obs[:, None], act[:, None]), "vmap(grad)")
    close(jacrev(out)(p, o32, a32), jacrev(out64)(p64, obs, act), "jacrev")
    tangent = {k: torch.randn(v.shape, generator=g, dtype=torch.float64) for k, v in p64.items()}
    got = jvp(lambda q: out(q, o32, a32), (p,), ({k: t.float() for k, t in tangent.items()},))
    close(got, jvp(lambda q: out64(q, obs, act), (p64,), (tangent,)), "jvp")
    # forward over reverse: a Hessian-vector product with no double backward
    hvp = jvp(lambda q: grad(f)(q, o32, a32), (p,), ({k: t.float() for k, t in tangent.items()},))[1]
    close(hvp, jvp(lambda q: grad(f64)(q, obs, act), (p64,), (tangent,))[1], "forward-over-reverse HVP")
    # an ensemble: parameters batched by vmap
    stacked = {k: torch.stack([v, 1.1 * v]) for k, v in p.items()}
    stacked64 = {k: torch.stack([v, 1.1 * v]) for k, v in p64.items()}
    ensemble = vmap(out, in_dims=(0, None, None))
    close(ensemble(stacked, o32, a32), vmap(out64, in_dims=(0, None, None))(stacked64, obs, act), "vmap over weights")
    if kernels == "on" and verb != "pi":  # pi's blocks are all Mish: fused too
        assert fused_calls["forward"] > 0  # the C forward ran under the transforms
    if kernels == "off":
        assert fused_calls["forward"] == 0


def test_forward_mode_dual_tensors_through_a_fused_block(kernel: object) -> None:
    import torch.autograd.forward_ad as fwad

    for act in ("mish", "simnorm"):
        layer, ref = shared_block(act), shared_block(act, torch.float64)
        tangent = torch.randn(16, WIDTH, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
        outs = []
        for m, dtype in ((layer, torch.float32), (ref, torch.float64)):
            with fwad.dual_level(), torch.no_grad():  # no_grad: as when planning
                y = m(fwad.make_dual(_inputs(dtype), tangent.to(dtype)))
                outs.append(fwad.unpack_dual(y).tangent)
        assert rel(outs[0], outs[1]) < f32_bound(2, WIDTH), act


# ---- the real consistency loss of a size-1 TD-MPC2 on walker-run shapes -----------------------

OBS, ACT, H, B = 24, 6, 3, 32


def walker_agents(**overrides: Any) -> tuple[TDMPC2Agent, TDMPC2Agent]:
    """A size-1 TD-MPC2 in float32 and the same weights in float64 (off the fused path)."""
    cfg = build(TDMPC2Config, {"task": "dmc/walker-run", "model_size": 1, "batch_size": B, "horizon": H, **overrides})
    torch.manual_seed(0)
    agent = TDMPC2Agent(cfg, OBS, ACT, 1000, episodic=False, device=torch.device("cpu"))
    with torch.no_grad():  # non-zero output layers, so that every term has curvature
        for p in agent.model.parameters():
            p.add_(0.05 * torch.randn_like(p))
        agent.model.target_Qs.load_state_dict(agent.model.Qs.state_dict())
    ref = copy.deepcopy(agent)
    ref.model.double()
    ref.scale.value = ref.scale.value.double()
    return agent, ref


def walker_batch(dtype: torch.dtype) -> dict[str, Tensor]:
    g = torch.Generator().manual_seed(1)
    batch = {
        "obs": torch.randn(H + 1, B, OBS, generator=g, dtype=torch.float64),
        "action": torch.rand(H, B, ACT, generator=g, dtype=torch.float64) * 2 - 1,
        "reward": torch.rand(H, B, 1, generator=g, dtype=torch.float64),
        "terminated": torch.zeros(H, B, 1, dtype=torch.float64),
    }
    return {k: v.to(dtype) for k, v in batch.items()}


# a rollout step is three 384-wide layers; a Hessian-vector product goes forward, back and back again
DEPTH, WIDE = 3 * H * 3, 384


def test_curvature_and_sharpness_of_the_consistency_loss(kernel: object, fused_calls: dict[str, int]) -> None:
    agent, ref = walker_agents()
    results = []
    for a, dtype in ((agent, torch.float32), (ref, torch.float64)):
        fn, params, _ = a.dynamics_loss(walker_batch(dtype))
        ps = param_list(params)
        loss, plain = gradient(fn, ps)
        _, curved = gradient(fn, ps, create_graph=True)
        v = torch.randn(sum(p.numel() for p in ps), generator=torch.Generator().manual_seed(3), dtype=torch.float64)
        hv = hvp_operator(fn, ps)(v.to(dtype))
        lam = hessian_top_eigenvalues(fn, params, k=1, max_iter=60, tol=1e-6)[0]
        r1 = first_order_sharpness(fn, params, rho=1e-2, steps=3)
        results.append((loss.detach(), flatten(plain), flatten([g.detach() for g in curved]), hv, lam, r1))
    assert fused_calls["forward"] > 0 and fused_calls["vjp"] > 0  # the float32 side ran the kernels
    (loss, plain, curved, hv, lam, r1), (loss64, plain64, _, hv64, lam64, r1_64) = results
    bound = f32_bound(DEPTH, WIDE)
    assert rel(loss, loss64) < bound
    assert rel(plain, plain64) < bound and rel(curved, plain64) < bound
    assert rel(hv, hv64) < bound, (rel(hv, hv64), bound)
    # Weyl: |d lambda| <= ||dH||; and each Lanczos run stops within its residual tolerance
    assert abs(lam - lam64) <= (bound + 2e-6) * abs(lam64), (lam, lam64)
    # R1 is a squared gradient norm at the ascent's end: twice the gradient's relative error
    assert abs(r1 - r1_64) <= 2 * bound * r1_64, (r1, r1_64)


def _same_draws(monkeypatch: pytest.MonkeyPatch) -> None:
    """Normal draws made in float64 and cast, so that a float32 and a float64 agent draw the same
    numbers (the TD targets' policy noise) from the same generator state."""
    randn_like = torch.randn_like
    monkeypatch.setattr(torch, "randn_like", lambda t, **kw: randn_like(t, dtype=torch.float64).to(t.dtype))


def _stepped_gradients(agent: TDMPC2Agent, batch: dict[str, Tensor]) -> Tensor:
    """The gradient the world-model optimizer is handed in one update (SAM's, when on)."""
    agent.model.train()
    torch.manual_seed(5)
    total, _, _, stats = agent.world_model_objective(batch)
    ps = [p for n, p in agent.model.named_parameters() if p.requires_grad and not n.startswith("pi_head")]
    grads = torch.autograd.grad(total, ps, allow_unused=True)
    return flatten([torch.zeros_like(p) if g is None else g for p, g in zip(ps, grads)])


@pytest.mark.parametrize("mode", ["term", "full"])
def test_the_sam_update_of_the_dynamics(kernel: object, mode: str, monkeypatch: pytest.MonkeyPatch) -> None:
    _same_draws(monkeypatch)
    agent, ref = walker_agents(**{"sam.rho": 1e-2, "sam.mode": mode, "dropout": 0.0})
    got = _stepped_gradients(agent, walker_batch(torch.float32))
    want = _stepped_gradients(ref, walker_batch(torch.float64))
    plain_agent, _ = walker_agents(**{"sam.rho": 0.0, "dropout": 0.0})
    plain = _stepped_gradients(plain_agent, walker_batch(torch.float32))
    assert rel(got, want) < f32_bound(DEPTH, WIDE), rel(got, want)
    assert rel(plain, want) > 100 * rel(got, want)  # SAM moved the gradient by far more than rounding


# ---- the official TD-MPC2's golden values, on the float32 path -----------------------------------

DATA = Path(__file__).parents[1] / "data" / "tdmpc2_official"


def test_the_first_official_update_in_float32(kernel: object, fused_calls: dict[str, int]) -> None:
    """The official code's recorded gradients of its first update (before any Adam step can
    amplify a rounding difference), through flatwm's float32 path."""
    from flatwm.world_models.tdmpc2_official import load_official_file

    golden = torch.load(DATA / "golden.pt", weights_only=True)["plain"]
    tiny = {"model_size": 1, "enc_dim": 32, "mlp_dim": 32, "latent_dim": 16, "num_q": 3, "dropout": 0.0}
    cfg = build(TDMPC2Config, {"task": "dmc/walker-walk", **tiny, "batch_size": 16, "sam.rho": 0.0})
    agent = TDMPC2Agent(cfg, 24, 6, 500, episodic=False, device=torch.device("cpu"))
    load_official_file(agent.model, DATA / golden["weights"])
    agent.model.train()
    batch = {k: v.float() for k, v in golden["batches"][0].items()}
    torch.manual_seed(7)
    total, terms, _, _ = agent.world_model_objective(batch)
    assert fused_calls["forward"] > 0
    infos = golden["updates"]["20.0"]["infos"][0]
    bound = f32_bound(3 * 3 * cfg.horizon, 32)
    for key in ("consistency", "reward", "value"):
        want = infos[f"{key}_loss"]
        assert abs(float(terms[key].detach()) - want) <= bound * abs(want), key
    assert abs(float(total.detach()) - infos["total_loss"]) <= bound * abs(infos["total_loss"])
    total.backward()
    norm = torch.nn.utils.clip_grad_norm_(agent.model.parameters(), 20.0)
    assert abs(float(norm) - infos["grad_norm"]) <= bound * infos["grad_norm"]
