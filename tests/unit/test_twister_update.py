"""TWISTER's update: the SAM second pass replays the first pass's random draws exactly, SAM
perturbs only what its target names, updates are seeded-deterministic, and a state round-trips."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from flatwm.agents.twister import SAM_TARGETS, TwisterAgent, TwisterConfig
from flatwm.buffers import StreamBuffer
from flatwm.config import build
from flatwm.rng import replayed, rng_snapshot
from flatwm.world_models.twister import COMPONENTS

CPU = torch.device("cpu")
SMALL = {
    "preset": "tiny",
    "batch_size": 3,
    "seq_len": 12,
    "horizon": 4,
    "cnn": 4,
    "stoch": 4,
    "classes": 4,
    "hidden": 32,
    "heads": 4,
    "blocks": 1,
    "context": 3,
    "cpc_steps": 3,
}


def agent(device: torch.device = CPU, **overrides: object) -> TwisterAgent:
    torch.manual_seed(0)
    return TwisterAgent(build(TwisterConfig, {**SMALL, **overrides}), (3, 64, 64), 4, device)


def batch(seed: int = 0) -> dict[str, torch.Tensor]:
    g = np.random.default_rng(seed)
    buf = StreamBuffer(200, SMALL["seq_len"], (3, 64, 64), 4)
    for i in range(60):
        a = F.one_hot(torch.tensor(int(g.integers(4))), 4).float()
        obs = torch.from_numpy(g.integers(0, 255, (3, 64, 64), dtype=np.uint8))
        buf.add(obs, a, float(g.integers(3)), float(i % 25 == 24), is_first=i % 25 == 0)
    return buf.sample(g, SMALL["batch_size"])


def test_replaying_the_generator_reproduces_the_first_pass_exactly() -> None:
    a, b = agent(), batch()
    a.model.train()
    start = rng_snapshot(a.device)
    first, aux = a._wm_losses(b, None)
    params = a._params(COMPONENTS)
    with replayed(start):  # what SAM's second pass does, here at w + 0
        again, _ = a._wm_losses(b, params)
    assert all(torch.equal(first[k], again[k]) for k in first)
    # the TSSM-only pass replays the dropout of the first pass's observe
    assert torch.equal(a._dynamics_kl_at(aux, b, a._params(("dynamics",))), first["kl_dynamics"])
    # without the replay the samples, dropout masks and crops differ, and so do the losses
    fresh, _ = a._wm_losses(b, params)
    assert not torch.equal(fresh["cpc"], first["cpc"])


def test_the_replay_covers_the_cpu_drawn_crops_on_a_device_with_its_own_generator(replay_device: torch.device) -> None:
    # on a GPU the crop boxes come from the CPU generator, the samples and dropout from the device's
    a = agent(replay_device)
    b = {k: v.to(replay_device) for k, v in batch().items()}
    a.model.train()
    start = rng_snapshot(a.device)
    first, _ = a._wm_losses(b, None)
    end = rng_snapshot(a.device)
    with replayed(start):
        again, _ = a._wm_losses(b, a._params(COMPONENTS))
        end_again = rng_snapshot(a.device)
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert torch.equal(end.cpu, end_again.cpu)
    assert end.on_device is None or torch.equal(end.on_device, end_again.on_device)


def grads_after_objective(target: str, rho: float) -> dict[str, torch.Tensor]:
    a, b = agent(**{"sam.target": target, "sam.rho": rho}), batch()
    a.model.train()
    torch.manual_seed(5)
    total, *_ = a.world_model_objective(b)
    total.backward()
    return {n: p.grad.clone() for n, p in a.model.named_parameters() if p.grad is not None}


def test_sam_on_the_tssm_changes_only_the_gradients_of_the_dynamics_kl() -> None:
    plain = grads_after_objective("dynamics", 0.0)
    sam = grads_after_objective("dynamics", 0.05)
    changed = {n for n in plain if not torch.allclose(plain[n], sam[n], rtol=1e-5, atol=1e-7)}
    assert changed, "SAM changed nothing"
    # the dynamics KL at the perturbed TSSM reaches the TSSM and, through the posteriors it reads,
    # the encoder; decoder, heads and CPC keep their plain gradients
    assert {n.split(".")[0] for n in changed} == {"dynamics", "encoder"}, sorted(changed)[:5]
    # as rho goes to 0 the encoder's gradient returns to the plain one: the perturbed KL still
    # reaches the encoder through the posteriors (it would lose that term if they were detached)
    tiny = grads_after_objective("dynamics", 1e-9)
    assert all(torch.allclose(plain[n], tiny[n], rtol=1e-4, atol=1e-5) for n in plain if n.startswith("encoder."))
    # the learned initial state and the mixer feed the KL too: the whole TSSM moves
    assert any(n.startswith("dynamics.transformer") for n in changed)
    assert any(n.startswith("dynamics.prior") for n in changed)


def test_sam_on_the_world_model_changes_every_module() -> None:
    plain = grads_after_objective("world_model", 0.0)
    sam = grads_after_objective("world_model", 0.05)
    changed = {n.split(".")[0] for n in plain if not torch.allclose(plain[n], sam[n], rtol=1e-5, atol=1e-7)}
    assert changed == set(SAM_TARGETS["world_model"][0])


def test_updates_are_deterministic_and_state_round_trips() -> None:
    infos = []
    for _ in range(2):
        a = agent()
        torch.manual_seed(3)
        infos.append([{k: v for k, v in a.update(batch(i)).items() if not k.startswith("time/")} for i in range(2)])
    assert infos[0] == infos[1]
    a, b2 = agent(), agent(**{"sam.rho": 0.0})
    torch.manual_seed(3)
    info = a.update(batch(0))
    assert info["sam/perturbation_norm"] == pytest.approx(1e-3, rel=1e-3)  # default rho: the paper's 1e-3
    assert {"image_loss", "kl_dynamics_loss", "cpc_loss", "cpc_acc_0", "actor_loss", "critic_loss"} <= set(info)
    b2.load_state_dict(a.state_dict())
    assert all(torch.equal(p, q) for p, q in zip(a.model.parameters(), b2.model.parameters()))
    assert b2.updates == 1 and torch.equal(a.returns_scale.high, b2.returns_scale.high)


def test_acting_keeps_an_attention_context_within_an_episode() -> None:
    a = agent()
    obs = torch.randint(0, 255, (3, 64, 64), dtype=torch.uint8)
    first = a.act(obs, t0=True, eval_mode=True)
    assert first.shape == (4,) and first.sum() == 1
    for _ in range(5):
        a.act(obs, t0=False, eval_mode=True)
    assert a._act_state[2].length == SMALL["context"]  # the cache keeps the last `context` steps
    a.act(obs, t0=True, eval_mode=True)
    assert a._act_state[2].length == 1  # a new episode starts without context
    v = a.value_estimate(obs)
    assert isinstance(v, float) and a._act_state[2].length == 1  # the running context is untouched


def test_bf16_autocast_updates_close_to_fp32() -> None:
    infos = {}
    for precision in ("fp32", "bf16"):
        a = agent(precision=precision)
        torch.manual_seed(3)
        infos[precision] = a.update(batch(0))
    for key in ("image_loss", "kl_dynamics_loss", "reward_loss", "cpc_loss", "critic_loss"):
        assert infos["bf16"][key] == pytest.approx(infos["fp32"][key], rel=0.05), key
