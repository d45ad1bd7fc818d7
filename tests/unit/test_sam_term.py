"""SAM on one loss term for a subset of parameters: gradient flow against a naive two-pass oracle."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from torch import Tensor, nn
from torch.func import functional_call

from flatwm.optim import perturbed, sam_objective, term_perturbation

SCALES = {"consistency": 20.0, "reward": 0.1}


class TinyWorldModel(nn.Module):
    """An encoder that feeds a latent dynamics model and a reward head, as in TD-MPC2."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.encoder = nn.Sequential(nn.Linear(5, 6), nn.Tanh())
        self.dynamics = nn.Sequential(nn.Linear(6 + 2, 7), nn.Tanh(), nn.Linear(7, 6))
        self.reward = nn.Linear(6 + 2, 1)
        self.double()


def batch(seed: int = 3) -> dict[str, Tensor]:
    g = torch.Generator().manual_seed(seed)
    horizon, size = 3, 8
    return {
        "obs": torch.randn(horizon + 1, size, 5, generator=g, dtype=torch.float64),
        "action": torch.randn(horizon, size, 2, generator=g, dtype=torch.float64),
        "reward": torch.randn(horizon, size, 1, generator=g, dtype=torch.float64),
    }


def consistency(
    model: TinyWorldModel, dyn_params: dict[str, Tensor] | None, z0: Tensor, b: dict[str, Tensor]
) -> Tensor:
    """Rolled-out latents vs encoded next observations (targets without gradient), weighted 0.5^t."""
    targets = model.encoder(b["obs"][1:]).detach()
    z, loss = z0, z0.new_zeros(())
    for t in range(b["action"].shape[0]):
        za = torch.cat([z, b["action"][t]], -1)
        z = model.dynamics(za) if dyn_params is None else functional_call(model.dynamics, dyn_params, (za,))
        loss = loss + 0.5**t * ((z - targets[t]) ** 2).mean()
    return loss / b["action"].shape[0]


def reward_loss(model: TinyWorldModel, b: dict[str, Tensor]) -> Tensor:
    z = model.encoder(b["obs"][:-1])
    return ((model.reward(torch.cat([z, b["action"]], -1)) - b["reward"]) ** 2).mean()


def efficient_grads(
    model: TinyWorldModel, b: dict[str, Tensor], rho: float, adaptive: bool = False
) -> tuple[dict[str, Tensor], dict]:
    dyn = dict(model.dynamics.named_parameters())
    z0 = model.encoder(b["obs"][0])
    losses = {"consistency": consistency(model, None, z0, b), "reward": reward_loss(model, b)}
    total, stats = sam_objective(
        losses, "consistency", dyn, lambda p: consistency(model, p, z0, b), rho, scales=SCALES, adaptive=adaptive
    )
    model.zero_grad()
    total.backward()
    return {k: p.grad.clone() for k, p in model.named_parameters()}, stats


def naive_grads(model: TinyWorldModel, b: dict[str, Tensor], rho: float, adaptive: bool = False) -> dict[str, Tensor]:
    """Two full forward-backward passes; the dynamics weights perturbed in place, then restored."""
    names = [k for k, _ in model.named_parameters()]
    params = [p for _, p in model.named_parameters()]
    dyn = list(model.dynamics.parameters())

    def terms() -> tuple[Tensor, Tensor]:
        return consistency(model, None, model.encoder(b["obs"][0]), b), reward_loss(model, b)

    c, r = terms()
    g_dyn = torch.autograd.grad(c, dyn, retain_graph=True)
    g_reward = torch.autograd.grad(r, params, allow_unused=True)
    trust = [p.detach().abs() if adaptive else torch.ones_like(p) for p in dyn]
    norm = math.sqrt(sum(float(((t * g) ** 2).sum()) for t, g in zip(trust, g_dyn)))
    saved = [p.detach().clone() for p in dyn]
    with torch.no_grad():
        for p, t, g in zip(dyn, trust, g_dyn):
            p.add_(rho * t * t * g / (norm + 1e-12))
    c_sharp, _ = terms()
    g_c = torch.autograd.grad(c_sharp, params, allow_unused=True)
    with torch.no_grad():
        for p, w in zip(dyn, saved):
            p.copy_(w)
    out = {}
    for k, p, gc, gr in zip(names, params, g_c, g_reward):
        zero = torch.zeros_like(p)
        out[k] = SCALES["consistency"] * (zero if gc is None else gc) + SCALES["reward"] * (zero if gr is None else gr)
    return out


@pytest.mark.parametrize("adaptive", [False, True])
@pytest.mark.parametrize("rho", [1e-3, 0.05, 0.5])
def test_term_sam_matches_naive_two_pass(rho: float, adaptive: bool) -> None:
    model, b = TinyWorldModel(), batch()
    fast, _ = efficient_grads(model, b, rho, adaptive)
    slow = naive_grads(copy.deepcopy(model), b, rho, adaptive)
    plain, _ = efficient_grads(model, b, 0.0)
    for k in fast:
        assert (fast[k] - slow[k]).abs().max() <= 1e-10, k
    # SAM changes the dynamics and (through z0) the encoder gradients, and nothing else
    assert all((fast[k] - plain[k]).abs().max() > 1e-9 for k in fast if k.startswith(("dynamics", "encoder")))
    assert all(torch.equal(fast[k], plain[k]) for k in fast if k.startswith("reward"))


def test_no_in_place_writes_and_stats() -> None:
    model, b = TinyWorldModel(), batch()
    versions = {k: p._version for k, p in model.named_parameters()}
    values = {k: p.detach().clone() for k, p in model.named_parameters()}
    _, stats = efficient_grads(model, b, 0.05)
    assert {k: p._version for k, p in model.named_parameters()} == versions
    assert all(torch.equal(p, values[k]) for k, p in model.named_parameters())
    assert math.isclose(stats["sam/perturbation_norm"], 0.05, rel_tol=1e-9)
    assert stats["sam/sharpness"] > 0  # a small ascent step raises the loss
    with torch.no_grad():
        unperturbed = float(consistency(model, None, model.encoder(b["obs"][0]), b))
    rise = stats["sam/sharpness"] / SCALES["consistency"]
    assert math.isclose(stats["sam/consistency_perturbed"] - rise, unperturbed, rel_tol=1e-12)


def test_rho_zero_skips_the_second_pass_and_equals_the_plain_loss() -> None:
    model, b = TinyWorldModel(), batch()
    z0 = model.encoder(b["obs"][0])
    losses = {"consistency": consistency(model, None, z0, b), "reward": reward_loss(model, b)}

    def must_not_run(p: dict[str, Tensor]) -> Tensor:
        raise AssertionError("re-evaluated with rho = 0")

    total, stats = sam_objective(
        losses, "consistency", dict(model.dynamics.named_parameters()), must_not_run, 0.0, scales=SCALES
    )
    assert stats == {}
    assert torch.equal(total, 20.0 * losses["consistency"] + 0.1 * losses["reward"])


def test_term_perturbation_leaves_out_unused_parameters() -> None:
    model, b = TinyWorldModel(), batch()
    params = dict(model.named_parameters())
    loss = reward_loss(model, b)
    e = term_perturbation(loss, params, 0.1)
    assert set(e) == {k for k in params if not k.startswith("dynamics")}
    assert math.isclose(math.sqrt(sum(float((v**2).sum()) for v in e.values())), 0.1, rel_tol=1e-9)
    p = perturbed(params, e)
    assert p["dynamics.0.weight"] is params["dynamics.0.weight"]
    loss.backward()  # the graph was retained


def test_bad_input_is_named() -> None:
    model, b = TinyWorldModel(), batch()
    dyn = dict(model.dynamics.named_parameters())
    losses = {"consistency": consistency(model, None, model.encoder(b["obs"][0]), b), "reward": reward_loss(model, b)}
    with pytest.raises(KeyError, match=r"\['dynamic'\] not among the loss terms \['consistency', 'reward'\]"):
        sam_objective(losses, "dynamic", dyn, lambda p: losses["consistency"], 0.1)
    with pytest.raises(KeyError, match="unknown loss terms"):
        sam_objective(losses, "consistency", dyn, lambda p: losses["consistency"], 0.1, scales={"value": 1.0})
    with pytest.raises(ValueError, match="does not depend on any"):
        term_perturbation(losses["reward"], dyn, 0.1)
    with pytest.raises(ValueError, match="must be a scalar"):
        term_perturbation(torch.ones(2, requires_grad=True) * 2, dyn, 0.1)
    with pytest.raises(KeyError, match="not given"):
        perturbed(dyn, {"nope": torch.zeros(1)})
    with pytest.raises(ValueError, match="rho must be"):
        term_perturbation(losses["reward"], dyn, -1.0)
