"""The offline study's metrics against oracles computed here one window at a time, and closed forms."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from flatwm.agents.tdmpc2 import TDMPC2Agent, TDMPC2Config
from flatwm.config import ConfigError, build, from_dict, to_dict
from flatwm.diagnostics.heldout import (
    discounted_returns,
    evenly,
    fixed_windows,
    rollout_errors,
    value_errors,
    value_starts,
)

OBS, ACT = 5, 2
TINY = {
    "model_size": 1,
    "latent_dim": 16,
    "mlp_dim": 32,
    "enc_dim": 32,
    "batch_size": 8,
    "task": "dmc/cartpole-swingup",
}


def episode(length: int, seed: int, terminated: bool = False) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    ep = {
        "obs": torch.randn(length + 1, OBS, generator=g),
        "action": torch.rand(length + 1, ACT, generator=g) * 2 - 1,
        "reward": torch.rand(length + 1, generator=g),
        "terminated": torch.zeros(length + 1),
    }
    ep["action"][0] = math.nan
    ep["reward"][0] = math.nan
    if terminated:
        ep["terminated"][-1] = 1.0
    return ep


def agent(seed: int = 0, episodic: bool = False) -> TDMPC2Agent:
    torch.manual_seed(seed)
    cfg = build(TDMPC2Config, TINY)
    a = TDMPC2Agent(cfg, OBS, ACT, 50, episodic, torch.device("cpu"))
    a.model.eval()
    return a


def test_windows_are_spread_evenly_over_every_start_and_hold_the_episodes_own_entries() -> None:
    eps = [episode(10, 0), episode(7, 1)]
    w = fixed_windows(eps, 3, 5)
    starts = [(0, t) for t in range(8)] + [(1, t) for t in range(5)]  # 13 starts of 3 transitions
    chosen = [starts[i] for i in evenly(13, 5)]
    assert evenly(13, 5) == [0, 3, 6, 9, 12] and w.count == 5
    for j, (e, t) in enumerate(chosen):
        torch.testing.assert_close(w.obs[:, j], eps[e]["obs"][t : t + 4], rtol=0, atol=0)
        torch.testing.assert_close(w.action[:, j], eps[e]["action"][t + 1 : t + 4], rtol=0, atol=0)
        torch.testing.assert_close(w.reward[:, j], eps[e]["reward"][t + 1 : t + 4], rtol=0, atol=0)
    assert fixed_windows(eps, 3, 100).count == 13  # fewer starts than asked: all of them
    with pytest.raises(ValueError, match="no episode holds a window of 11 transitions"):
        fixed_windows(eps, 11, 4)


def test_open_loop_errors_equal_a_window_by_window_rollout() -> None:
    a, eps = agent(), [episode(12, 2), episode(9, 3)]
    K = 6
    w = fixed_windows(eps, K, 7)
    got = rollout_errors(a, w)
    m = a.model
    latent, reward = torch.zeros(K, dtype=torch.float64), torch.zeros(K, dtype=torch.float64)
    with torch.no_grad():
        for j in range(w.count):  # one window at a time, one step at a time
            z = m.encode(w.obs[0, j : j + 1])
            for k in range(K):
                r_hat = m.two_hot.decode(m.reward(z, w.action[k, j : j + 1]))
                reward[k] += abs(float(r_hat) - float(w.reward[k, j]))
                z = m.next(z, w.action[k, j : j + 1])
                target = m.encode(w.obs[k + 1, j : j + 1])
                latent[k] += float(((z - target) ** 2).mean())
    torch.testing.assert_close(torch.tensor(got["latent"], dtype=torch.float64), latent / w.count, rtol=1e-5, atol=1e-9)
    torch.testing.assert_close(torch.tensor(got["reward"], dtype=torch.float64), reward / w.count, rtol=1e-5, atol=1e-9)


def test_the_horizon_consistency_is_the_updates_own_consistency_term() -> None:
    a, eps = agent(1), [episode(20, 4)]
    w = fixed_windows(eps, a.cfg.horizon, 8).head(a.cfg.horizon)
    got = rollout_errors(a, w)["consistency"]
    batch = {
        "obs": w.obs,
        "action": w.action,
        "reward": w.reward.unsqueeze(-1),
        "terminated": w.terminated.unsqueeze(-1),
    }
    with torch.no_grad():
        terms, _ = a._model_losses(batch, None)
        # and by hand: sum_t rho^t MSE(z-hat_{t+1}, z_{t+1}) / H
        z, targets, by_hand = a.model.encode(w.obs[0]), a.model.encode(w.obs[1:]), 0.0
        for t in range(a.cfg.horizon):
            z = a.model.next(z, w.action[t])
            by_hand += a.cfg.rho**t * float(F.mse_loss(z, targets[t]))
    assert got == pytest.approx(float(terms["consistency"]), rel=1e-6)
    assert got == pytest.approx(by_hand / a.cfg.horizon, rel=1e-6)


def test_discounted_returns_match_the_geometric_series() -> None:
    r, gamma = 0.7, 0.9
    g = discounted_returns(torch.full((6,), r, dtype=torch.float64).numpy(), gamma)
    for t in range(6):
        assert g[t] == pytest.approx(r * (1 - gamma ** (6 - t)) / (1 - gamma), rel=1e-12)


def test_value_starts_keep_a_cut_return_only_where_its_tail_is_light_and_every_start_of_a_terminated_one() -> None:
    cut, done = episode(6, 5), episode(4, 6, terminated=True)
    # gamma 0.5, tail 0.25: a return cut T - t steps on leaves weight 0.5^(T-t) out; kept when T - t >= 2
    starts = value_starts([cut, done], 0.5, 0.25)
    assert [(e, t) for e, t, _ in starts] == [(0, t) for t in range(5)] + [(1, t) for t in range(4)]
    g = discounted_returns(done["reward"][1:].double().numpy(), 0.5)
    assert [x for e, _, x in starts if e == 1] == pytest.approx(list(g), rel=1e-12)
    with pytest.raises(ValueError, match="tail must be in"):
        value_starts([cut], 0.5, 1.0)


def test_value_error_compares_the_mean_of_all_q_heads_at_the_logged_action_with_the_return() -> None:
    a = agent(2)
    a.discount = 0.5
    ep = episode(8, 7)
    got = value_errors(a, [ep], tail=0.2, count=100)
    starts = value_starts([ep], 0.5, 0.2)
    errors = []
    with torch.no_grad():
        for _, t, ret in starts:
            z = a.model.encode(ep["obs"][t : t + 1])
            q = a.model.two_hot.decode(a.model.Q(z, ep["action"][t + 1 : t + 2])).mean()
            errors.append(float(q) - ret)
    assert got["value_starts"] == len(starts) == 6
    assert got["value_bias"] == pytest.approx(sum(errors) / len(errors), rel=1e-5)
    assert got["value_mae"] == pytest.approx(sum(map(abs, errors)) / len(errors), rel=1e-5)
    mean = sum(errors) / len(errors)
    assert got["value_centred_mae"] == pytest.approx(sum(abs(e - mean) for e in errors) / len(errors), rel=1e-5)


def test_offline_config_refuses_the_online_loops_keys_and_a_dataset_it_cannot_find() -> None:
    from flatwm.train.offline import OfflineConfig

    base = {**TINY, "data_dir": "d"}
    with pytest.raises(ConfigError, match=r"steps=5000: an offline run counts updates"):
        build(OfflineConfig, {**base, "steps": 5000})
    with pytest.raises(ConfigError, match="dataset='random' is a name, which needs data_dir"):
        build(OfflineConfig, {**TINY})
    with pytest.raises(ConfigError, match=r"r1_radii must be radii > 0, got \[-0.1\]"):
        build(OfflineConfig, {**base, "r1_radii": [1e-3, -0.1]})
    with pytest.raises(ConfigError, match="heldout_episodes"):
        build(OfflineConfig, {**base, "heldout_episodes": 0})
    cfg = build(OfflineConfig, {**base, "dataset": "planned"})
    assert str(cfg.dataset_file()) == "d/dmc-cartpole-swingup/planned.pt"
    # a saved config (buffer_size resolved to the suite's) is rebuilt as it was; another size is still refused
    assert from_dict(OfflineConfig, to_dict(cfg)) == cfg
    with pytest.raises(ConfigError, match=r"buffer_size=5: an offline run counts updates"):
        build(OfflineConfig, {**base, "buffer_size": 5})


def test_split_by_episode_holds_out_the_last_ones_and_refuses_to_hold_out_everything() -> None:
    from flatwm.train.offline import split_episodes

    eps = [episode(5, i) for i in range(4)]
    train, held = split_episodes({"episodes": eps}, 1, 3)
    assert [e is x for e, x in zip(train + held, eps)] == [True] * 4 and len(held) == 1
    with pytest.raises(ValueError, match="has 4 episode\\(s\\): holding out heldout_episodes=4 leaves none"):
        split_episodes({"episodes": eps}, 4, 3)
    with pytest.raises(ValueError, match="no held-out episode is as long as the training horizon 6"):
        split_episodes({"episodes": [episode(8, 9), episode(5, 10)]}, 1, 6)
