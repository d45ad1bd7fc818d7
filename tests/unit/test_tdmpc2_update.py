"""The TD-MPC2 update in float64: the official loss, and SAM perturbing only what its target names."""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor

from flatwm.agents.tdmpc2 import SAM_TARGETS, TDMPC2Agent, TDMPC2Config
from flatwm.config import build
from flatwm.rng import replayed, rng_snapshot

OBS, ACT, H, B = 5, 2, 3, 8
CPU = torch.device("cpu")


def tiny_agent(episodic: bool = False, device: torch.device = CPU, **overrides) -> TDMPC2Agent:
    cfg = build(
        TDMPC2Config,
        {
            "task": "dmc/cartpole-swingup",
            "model_size": 1,
            "latent_dim": 16,
            "mlp_dim": 32,
            "enc_dim": 32,
            "num_q": 3,
            "batch_size": B,
            "horizon": H,
            "dropout": 0.3,  # large, so that a mismatched dropout mask would show
            **overrides,
        },
    )
    torch.manual_seed(0)
    agent = TDMPC2Agent(cfg, OBS, ACT, 500, episodic=episodic, device=device)
    agent.model.double()
    agent.scale.value = agent.scale.value.double()
    with torch.no_grad():  # non-zero output layers, so every loss has gradients everywhere
        for p in agent.model.parameters():
            p.add_(0.05 * torch.randn_like(p))
        agent.model.target_Qs.load_state_dict(agent.model.Qs.state_dict())
    return agent


def make_batch(seed: int = 1, device: torch.device = CPU) -> dict[str, Tensor]:
    g = torch.Generator().manual_seed(seed)
    batch = {
        "obs": torch.randn(H + 1, B, OBS, generator=g, dtype=torch.float64),
        "action": torch.rand(H, B, ACT, generator=g, dtype=torch.float64) * 2 - 1,
        "reward": torch.rand(H, B, 1, generator=g, dtype=torch.float64) * 4 - 2,
        "terminated": (torch.rand(H, B, 1, generator=g) < 0.2).double(),
    }
    return {k: v.to(device) for k, v in batch.items()}


def params(agent: TDMPC2Agent) -> dict[str, Tensor]:
    return {k: p for k, p in agent.model.named_parameters() if p.requires_grad and not k.startswith("pi_head")}


def grads_of(loss: Tensor, ps: dict[str, Tensor]) -> dict[str, Tensor]:
    gs = torch.autograd.grad(loss, list(ps.values()), allow_unused=True, retain_graph=True)
    return {k: torch.zeros_like(p) if g is None else g for (k, p), g in zip(ps.items(), gs)}


def objective_grads(agent: TDMPC2Agent, batch: dict[str, Tensor], seed: int = 123) -> tuple[dict[str, Tensor], dict]:
    agent.model.train()
    torch.manual_seed(seed)
    total, _, _, stats = agent.world_model_objective(batch)
    return grads_of(total, params(agent)), stats


def official_total_loss(agent: TDMPC2Agent, batch: dict[str, Tensor]) -> Tensor:
    """The official update's loss, written as the reference writes it (loops over t and heads)."""
    m, cfg = agent.model, agent.cfg
    with torch.no_grad():
        next_z = m.encode(batch["obs"][1:])
        pi_action, _ = m.pi(next_z)
        idx = torch.randperm(cfg.num_q)[:2].tolist()
        q = m.two_hot.decode(m.target_Qs(torch.cat([next_z, pi_action], -1), idx)).min(0).values
        td = batch["reward"] + agent.discount * (1 - batch["terminated"]) * q
    z = m.encode(batch["obs"][0])
    zs, consistency = [z], 0
    for t in range(H):
        z = m.next(z, batch["action"][t])
        consistency = consistency + F.mse_loss(z, next_z[t]) * cfg.rho**t
        zs.append(z)
    zs = torch.stack(zs)
    qs = m.Q(zs[:-1], batch["action"])
    reward_preds = m.reward(zs[:-1], batch["action"])
    reward_loss, value_loss = 0, 0
    for t in range(H):
        reward_loss = reward_loss + m.two_hot.cross_entropy(reward_preds[t], batch["reward"][t]).mean() * cfg.rho**t
        for k in range(cfg.num_q):
            value_loss = value_loss + m.two_hot.cross_entropy(qs[k, t], td[t]).mean() * cfg.rho**t
    termination = 0.0
    if m.termination_head is not None:
        termination = F.binary_cross_entropy_with_logits(m.termination(zs[1:]), batch["terminated"])
    return (
        cfg.consistency_coef * consistency / H
        + cfg.reward_coef * reward_loss / H
        + cfg.value_coef * value_loss / (H * cfg.num_q)
        + cfg.termination_coef * termination
    )


@pytest.mark.parametrize("episodic", [False, True])
def test_rho_zero_objective_is_the_official_loss(episodic: bool) -> None:
    agent, batch = tiny_agent(episodic, **{"sam.rho": 0.0}), make_batch()
    ours, stats = objective_grads(agent, batch)
    agent.model.train()
    torch.manual_seed(123)
    reference = grads_of(official_total_loss(agent, batch), params(agent))
    assert stats == {}
    for k in ours:
        assert (ours[k] - reference[k]).abs().max() <= 1e-12, k
    assert all(ours[k].abs().max() > 0 for k in ours if not k.startswith("target"))


def naive_sam_grads(agent: TDMPC2Agent, batch: dict[str, Tensor], rho: float, full: bool = False) -> dict[str, Tensor]:
    """Two full passes with the target parameters perturbed in place and restored."""
    components, terms_named = SAM_TARGETS[agent.cfg.sam.target]
    agent.model.train()
    ps = params(agent)
    target = [p for c in components for p in agent.model.component(c).parameters()]
    torch.manual_seed(123)
    terms, _ = agent._model_losses(batch, None)
    scales = agent._scales(terms)
    sharpened = sum(scales[k] * terms[k] for k in terms_named)
    g = torch.autograd.grad(sharpened, target, retain_graph=True)
    norm = math.sqrt(sum(float((x**2).sum()) for x in g))
    others = grads_of(sum(scales[k] * v for k, v in terms.items() if k not in terms_named), ps)
    saved = [p.detach().clone() for p in target]
    with torch.no_grad():
        for p, gi in zip(target, g):
            p.add_(rho * gi / (norm + 1e-12))
    torch.manual_seed(123)
    terms2, _ = agent._model_losses(batch, None)
    if full:
        result = grads_of(sum(scales[k] * v for k, v in terms2.items()), ps)
    else:
        sharp = grads_of(sum(scales[k] * terms2[k] for k in terms_named), ps)
        result = {k: others[k] + sharp[k] for k in ps}
    with torch.no_grad():
        for p, w in zip(target, saved):
            p.copy_(w)
    return result


@pytest.mark.parametrize("episodic", [False, True])
@pytest.mark.parametrize(
    "target,mode", [("dynamics", "term"), ("dynamics+encoder", "term"), ("reward_value", "term"), ("dynamics", "full")]
)
def test_sam_gradients_match_naive_in_place_implementation(target: str, mode: str, episodic: bool) -> None:
    rho = 0.05
    agent, batch = tiny_agent(episodic, **{"sam.rho": rho, "sam.target": target, "sam.mode": mode}), make_batch()
    before = {k: p.detach().clone() for k, p in agent.model.named_parameters()}
    ours, stats = objective_grads(agent, batch)
    assert all(torch.equal(p, before[k]) for k, p in agent.model.named_parameters()), "live weights were written"
    naive = naive_sam_grads(agent, batch, rho, full=mode == "full")
    for k in ours:
        assert (ours[k] - naive[k]).abs().max() <= 1e-10, k
    assert math.isclose(stats["sam/perturbation_norm"], rho, rel_tol=1e-9)

    plain, _ = objective_grads(tiny_agent(episodic, **{"sam.rho": 0.0}), batch)
    # what feels SAM: the perturbed weights and everything upstream of the sharpened terms
    upstream = ("dynamics", "encoder")
    touched = {"dynamics": upstream, "dynamics+encoder": upstream, "reward_value": ("reward_head", "Qs", *upstream)}[
        target
    ]
    for k in ours:
        if mode == "term" and not k.startswith(touched):
            assert torch.equal(ours[k], plain[k]), f"{k} must keep its plain gradient"
        elif k.startswith(touched):
            assert (ours[k] - plain[k]).abs().max() > 1e-9, f"{k} must feel SAM"


@pytest.mark.parametrize("episodic", [False, True])
@pytest.mark.parametrize("mode", ["term", "full"])
def test_sam_on_the_world_model_is_standard_sam_on_the_official_loss(mode: str, episodic: bool) -> None:
    # the oracle: plain autograd on the loop-by-loop official loss, every world-model weight moved
    # in place by e = rho g / ||g|| (g its gradient), the gradient taken there, the weights restored
    rho = 0.05
    agent = tiny_agent(episodic, **{"sam.rho": rho, "sam.target": "world_model", "sam.mode": mode})
    batch = make_batch()
    before = {k: p.detach().clone() for k, p in agent.model.named_parameters()}
    ours, stats = objective_grads(agent, batch)
    assert all(torch.equal(p, before[k]) for k, p in agent.model.named_parameters()), "live weights were written"
    ps = params(agent)
    agent.model.train()
    torch.manual_seed(123)
    g = grads_of(official_total_loss(agent, batch), ps)
    norm = math.sqrt(sum(float((x**2).sum()) for x in g.values()))
    with torch.no_grad():
        for k, p in ps.items():
            p.add_(rho * g[k] / (norm + 1e-12))
    torch.manual_seed(123)
    reference = grads_of(official_total_loss(agent, batch), ps)
    with torch.no_grad():
        for k, p in ps.items():
            p.copy_(before[k])
    for k in ours:
        assert (ours[k] - reference[k]).abs().max() <= 1e-10, k
    assert math.isclose(stats["sam/perturbation_norm"], rho, rel_tol=1e-9)
    # every world-model component feels it, the termination head where the task has one
    plain, _ = objective_grads(tiny_agent(episodic, **{"sam.rho": 0.0}), batch)
    components = {k.split(".")[0] for k in ours if (ours[k] - plain[k]).abs().max() > 1e-9}
    expected = {"encoder", "dynamics", "reward_head", "Qs"} | ({"termination_head"} if episodic else set())
    assert components == expected


def test_sam_passes_replay_every_generator_on_a_device_with_its_own(replay_device: torch.device) -> None:
    # on a GPU the dropout masks come from the device's generator and the pair of target Q-heads
    # from the CPU's: the second pass must see both again (8 heads: 28 pairs to tell apart)
    agent = tiny_agent(True, replay_device, num_q=8)
    batch = make_batch(device=replay_device)
    agent.model.train()
    start = rng_snapshot(replay_device)
    first, _ = agent._model_losses(batch, None)
    end = rng_snapshot(replay_device)
    with replayed(start):  # what sam.mode=full recomputes, here at w + 0
        again, _ = agent._model_losses(batch, agent._params(("encoder", "dynamics", "Qs")))
        end_again = rng_snapshot(replay_device)
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert torch.equal(end.cpu, end_again.cpu)
    assert end.on_device is None or torch.equal(end.on_device, end_again.on_device)
    # the whole SAM step in full mode: as the in-place implementation, whose passes are seeded alike
    rho = 0.05
    agent = tiny_agent(True, replay_device, num_q=8, **{"sam.rho": rho, "sam.mode": "full"})
    ours, _ = objective_grads(agent, batch)
    naive = naive_sam_grads(agent, batch, rho, full=True)
    for k in ours:
        assert (ours[k] - naive[k]).abs().max() <= 1e-10, k


def run_update(agent: TDMPC2Agent, batch: dict[str, Tensor]) -> dict[str, Tensor]:
    torch.manual_seed(7)
    agent.update(batch)
    return {k: v.detach().clone() for k, v in agent.model.state_dict().items()}


def test_full_update_with_sam_on_dynamics_leaves_heads_and_policy_as_plain() -> None:
    batch = make_batch()
    plain = run_update(tiny_agent(**{"sam.rho": 0.0}), batch)
    sam = run_update(tiny_agent(**{"sam.rho": 0.05}), batch)
    same = ("reward_head", "Qs", "target_Qs", "pi_head")
    for k in plain:
        if k.startswith(same):
            assert torch.equal(plain[k], sam[k]), k
    assert any(not torch.equal(plain[k], sam[k]) for k in plain if k.startswith("dynamics"))


def test_sam_on_policy_touches_only_the_policy() -> None:
    batch = make_batch()
    plain = run_update(tiny_agent(**{"sam.rho": 0.0}), batch)
    agent = tiny_agent(**{"sam.rho": 0.05, "sam.target": "policy"})
    torch.manual_seed(7)
    info = agent.update(batch)
    sam = agent.model.state_dict()
    assert info["sam/perturbation_norm"] == pytest.approx(0.05, rel=1e-9)
    for k in plain:
        if k.startswith("pi_head"):
            assert not torch.equal(plain[k], sam[k]), k
        else:
            assert torch.equal(plain[k], sam[k]), k


def test_every_k_skips_sam_between_ascent_updates() -> None:
    batch = make_batch()
    agent = tiny_agent(**{"sam.rho": 0.05, "sam.every": 2})
    reference = tiny_agent(**{"sam.rho": 0.05})
    infos = []
    for i in range(3):
        reference.cfg.sam.rho = 0.05 if i % 2 == 0 else 0.0
        torch.manual_seed(i)
        infos.append(agent.update(batch))
        torch.manual_seed(i)
        reference.update(batch)
    assert ["sam/perturbation_norm" in x for x in infos] == [True, False, True]
    for (k, a), b in zip(agent.model.state_dict().items(), reference.model.state_dict().values()):
        assert torch.equal(a, b), k


def test_update_is_deterministic_and_state_round_trips() -> None:
    batch = make_batch()
    a, b = tiny_agent(), tiny_agent()
    assert run_update(a, batch).keys() == run_update(b, batch).keys()
    for (k, x), y in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        assert torch.equal(x, y), k
    c = tiny_agent()
    c.load_state_dict(copy.deepcopy(a.state_dict()))
    torch.manual_seed(9)
    a.update(batch)
    torch.manual_seed(9)
    c.update(batch)
    assert all(torch.equal(x, y) for x, y in zip(a.model.state_dict().values(), c.model.state_dict().values()))
    assert c.updates == a.updates == 2
