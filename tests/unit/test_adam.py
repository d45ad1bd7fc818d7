"""flatwm's Adam (torch's fused kernel where there is one) against the per-tensor loop the
official TD-MPC2 runs on the CPU: the same update up to the order of rounding, in both precisions
(measured: after 20 steps 7 of 6,144 float32 weights one or two ulp apart, 1 float64 weight at
1e-15 relative). The official-code oracle (test_tdmpc2_official) holds at 1e-15 with it."""

from __future__ import annotations

import pytest
import torch

from flatwm.agents.tdmpc2 import TDMPC2Agent, TDMPC2Config
from flatwm.config import build
from flatwm.optim import adam


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_adam_follows_the_loop_on_the_agents_groups(dtype: torch.dtype) -> None:
    cfg = build(TDMPC2Config, {"task": "dmc/walker-run", "model_size": 1, "mlp_dim": 64, "latent_dim": 32})
    agent = TDMPC2Agent(cfg, 24, 6, 500, False, torch.device("cpu"))
    assert agent.optim.defaults["fused"] and agent.pi_optim.defaults["fused"]
    groups = [[p.detach().to(dtype).clone().requires_grad_() for p in g["params"]] for g in agent.optim.param_groups]
    twins = [[p.detach().clone().requires_grad_() for p in g] for g in groups]
    lrs = [g["lr"] for g in agent.optim.param_groups]  # the encoder's 0.3x learning rate included
    ours = adam([{"params": g, "lr": lr} for g, lr in zip(groups, lrs)], lr=cfg.lr)
    loop = torch.optim.Adam([{"params": g, "lr": lr} for g, lr in zip(twins, lrs)], lr=cfg.lr, foreach=False)
    gen = torch.Generator().manual_seed(0)
    steps = 20
    for step in range(steps):
        for a, b in zip(sum(groups, []), sum(twins, [])):
            a.grad = torch.randn(a.shape, dtype=dtype, generator=gen) * 10.0 ** (-step % 4)
            b.grad = a.grad.clone()
        ours.step()
        loop.step()
    # Rounding of the weight (relative), and of each step of size about lr (absolute): a weight near
    # zero keeps every step's rounding, and the fused kernel rounds differently per CPU (its vector
    # width), so the absolute part grows with the steps. A wrong lr, beta or eps is off by ~lr * 0.1.
    ulp = torch.finfo(dtype).eps
    for a, b in zip(sum(groups, []), sum(twins, [])):
        torch.testing.assert_close(a, b, rtol=4 * ulp, atol=2 * ulp * cfg.lr * steps)


def test_adam_falls_back_where_no_fused_kernel_exists() -> None:
    floats = [torch.zeros(3, requires_grad=True)]
    assert adam(floats, lr=1e-3).defaults["fused"]
    complex_param = [torch.zeros(3, dtype=torch.complex64, requires_grad=True)]
    assert not adam(complex_param, lr=1e-3).defaults["fused"]
