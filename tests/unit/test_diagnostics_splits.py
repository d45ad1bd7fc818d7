"""The data diagnostics are measured on: the train split's weights in closed form, and lambda_max
of a split's whole loss against the full Hessian of that loss."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from torch import Tensor, nn
from torch.func import functional_call

from flatwm.diagnostics.run import split_curvature
from flatwm.diagnostics.sharpness import first_order_sharpness
from flatwm.diagnostics.splits import Split, exposure, train_split


def test_exposure_counts_the_draws_of_every_update_in_closed_form() -> None:
    # episodes of 500 transitions (498 windows of horizon 3) filed at steps 500 and 1000; 500
    # updates at step 500 (seeding), then one per step through step 1010
    ep0, ep1 = exposure([500, 500], [500, 1000], 1010, 500, 3)
    assert ep0 == pytest.approx(500 / 498 + 499 / 498 + 11 / 996)
    assert ep1 == pytest.approx(11 / 996)
    assert (ep0 + ep1) * 498 == pytest.approx(1010)  # every update draws from one of them


def _episode(length: int, seed: int) -> dict[str, Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "obs": torch.randn(length + 1, 3, generator=g),
        "action": torch.randn(length + 1, 2, generator=g),
        "reward": torch.randn(length + 1, generator=g),
        "terminated": torch.zeros(length + 1),
    }


def _checkpoint(unfiled: int, updates: int) -> dict:
    # episodes of 20 transitions filed at steps 20 and 40; seeding 20 steps; `unfiled`
    # transitions of the episode in progress taken since
    return {
        "buffer": {"episodes": [_episode(20, 0), _episode(20, 1)], "num_episodes": 2},
        "loop": {"step": 40 + unfiled, "entries": [None] * (unfiled + 1)},
        "agent": {"updates": updates},
    }


def test_the_train_split_weights_each_window_by_the_updates_that_could_draw_it() -> None:
    cfg = SimpleNamespace(horizon=3, batch_size=8, seed_steps=20)
    split = train_split(cfg, _checkpoint(unfiled=5, updates=20 + 19 + 5), episode_length=20)
    windows = 20 + 1 - 3  # 18 per episode
    first, second = 20 / windows + 19 / windows + 5 / (2 * windows), 5 / (2 * windows)
    assert split.info["draws_per_window"] == pytest.approx([first, second])
    assert split.info["updates"] == 44 and split.info["kept_share_of_draws"] == pytest.approx(1.0)
    # each episode in batches of at most 8 windows (8, 8, 2), each weighted by its windows' draws
    sizes = [b["action"].shape[1] for b in split.batches]
    assert sizes == [8, 8, 2, 8, 8, 2] and split.info["windows"] == 36
    assert split.weights == pytest.approx([first * n for n in sizes[:3]] + [second * n for n in sizes[3:]])
    # the windows are the episode's, in order, time-major as the replay samples them
    ep = _checkpoint(5, 44)["buffer"]["episodes"][1]
    assert torch.equal(split.batches[4]["obs"][:, 0], ep["obs"][8:12])
    assert torch.equal(split.batches[4]["action"][:, 0], ep["action"][9:12])
    with pytest.raises(ValueError, match="gives 44 updates up to step 44 but the agent made 45"):
        train_split(cfg, _checkpoint(unfiled=5, updates=45), episode_length=20)
    seeding = SimpleNamespace(horizon=3, batch_size=8, seed_steps=100)
    with pytest.raises(ValueError, match="no update has drawn from the replay yet"):
        train_split(seeding, _checkpoint(unfiled=5, updates=0), episode_length=20)


def test_the_last_episode_of_a_cpu_mini_schedule_weighs_what_its_one_update_drew() -> None:
    # cpu-mini's schedule, scaled down: two random episodes, all of the seeding updates at the
    # step the second is filed, one update per step of the third (planned) episode, which is
    # filed at the last step just before the last update. The replay holds three episodes, but
    # the run's updates drew the third one's windows 1/60 as often as the first two's
    cfg = SimpleNamespace(horizon=3, batch_size=32, seed_steps=40)
    state = {
        "buffer": {"episodes": [_episode(20, i) for i in range(3)], "num_episodes": 3},
        "loop": {"step": 61, "entries": [None] * 2},
        "agent": {"updates": 40 + 19 + 1},
    }
    split = train_split(cfg, state, episode_length=20)
    old, last = split.info["draws_per_window"][0], split.info["draws_per_window"][2]
    assert old == pytest.approx(59 / 36 + 1 / 54) and last == pytest.approx(1 / 54)
    total = sum(split.weights)
    assert sum(split.weights[2:]) / total == pytest.approx(18 * last / (18 * (2 * old + last)))
    assert sum(split.weights[2:]) / total < 0.006  # not the third of the data a uniform draw from the replay gives


class Regression:
    """A stand-in agent with the diagnostics interface: the MSE of a tiny MLP on a batch."""

    def __init__(self) -> None:
        torch.manual_seed(0)
        self.model = nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2)).double()

    def dynamics_loss(self, batch: dict[str, Tensor]):  # noqa: ANN201 - the agents' signature
        def loss() -> Tensor:
            return ((self.model(batch["x"]) - batch["y"]) ** 2).mean()

        return loss, dict(self.model.named_parameters()), ((self.model(batch["x"]) - batch["y"]) ** 2).mean(-1)


def _flat_loss(
    model: nn.Module, batches: list[dict[str, Tensor]], shares: list[float]
) -> tuple[Callable[[Tensor], Tensor], Tensor]:
    """The split's weighted MSE as a function of one flat parameter vector (built independently of
    split_curvature, by a functional call), and the model's parameters as that vector."""
    names = [k for k, _ in model.named_parameters()]
    shapes = [p.shape for p in model.parameters()]
    flat = torch.cat([p.detach().reshape(-1) for p in model.parameters()])

    def f(w: Tensor) -> Tensor:
        params = {k: part.view(s) for k, part, s in zip(names, torch.split(w, [math.prod(s) for s in shapes]), shapes)}
        return sum(
            c * ((functional_call(model, params, (b["x"],)) - b["y"]) ** 2).mean() for c, b in zip(shares, batches)
        )

    return f, flat


def _batches(seed: int) -> list[dict[str, Tensor]]:
    """Three float64 regression batches of 16, 9 and 4 samples."""
    g = torch.Generator().manual_seed(seed)
    return [
        {
            "x": torch.randn(n, 3, generator=g, dtype=torch.float64),
            "y": torch.randn(n, 2, generator=g, dtype=torch.float64),
        }
        for n in (16, 9, 4)
    ]


def _hessian(model: nn.Module, batches: list[dict[str, Tensor]], shares: list[float]) -> Tensor:
    f, flat = _flat_loss(model, batches, shares)
    return torch.func.hessian(f)(flat)


def test_lambda_max_is_that_of_the_splits_whole_weighted_loss() -> None:
    agent = Regression()
    batches = _batches(3)
    weights = [16.0, 9.0 * 3, 4.0 * 0.5]
    out = split_curvature(agent, Split("test", "three batches", batches, weights), k=2, max_iter=60, seed=0, slq=False)
    total = sum(weights)
    exact = torch.linalg.eigvalsh(_hessian(agent.model, batches, [w / total for w in weights])).flip(0)[:2].tolist()
    assert out["hessian_top_eigenvalues"] == pytest.approx(exact, rel=1e-6)
    per_batch = [torch.linalg.eigvalsh(_hessian(agent.model, [b], [1.0])).max().item() for b in batches]
    assert out["per_batch_lambda_max"] == pytest.approx(per_batch, rel=1e-6)
    # the mean of per-batch maxima is not the split's lambda_max (it is biased upwards)
    assert out["per_batch_spread"]["mean"] > 1.05 * out["lambda_max"]


def test_r1_is_that_of_the_splits_whole_weighted_loss() -> None:
    """R1 per split against the same ascent on an independently built weighted loss (a functional
    call over a flat parameter vector), and radius 0's ||grad||^2 against torch.func's gradient."""
    agent = Regression()
    batches = _batches(4)
    weights = [16.0, 9.0 * 3, 4.0 * 0.5]
    split = Split("test", "three batches", batches, weights)
    before = [p.detach().clone() for p in agent.model.parameters()]
    out = split_curvature(agent, split, k=1, max_iter=40, seed=0, slq=False, radii=(0.1, 1e-2, 0.1))
    assert all(torch.equal(a, b) for a, b in zip(before, agent.model.parameters()))  # restored bit for bit
    assert sorted(out["r1"]) == ["0", "0.01", "0.1"]
    f, flat = _flat_loss(agent.model, batches, [w / sum(weights) for w in weights])
    assert out["r1"]["0"] == pytest.approx(float((torch.func.grad(f)(flat) ** 2).sum()), rel=1e-10)
    w = flat.clone().requires_grad_(True)
    for rho in (1e-2, 0.1):
        independent = first_order_sharpness(lambda: f(w), [w], rho, seed=0)
        assert out["r1"][f"{rho:g}"] == pytest.approx(independent, rel=1e-8)
        assert out["r1"][f"{rho:g}"] >= out["r1"]["0"]
    assert out["r1"]["0.1"] >= out["r1"]["0.01"]


@pytest.mark.parametrize("bad", [-1e-3, float("nan"), float("inf")])
def test_a_bad_r1_radius_is_refused_before_any_work(tmp_path: Path, bad: float) -> None:
    from flatwm.diagnostics.run import diagnose_run

    with pytest.raises(ValueError, match=r"R1 radii must be finite and >= 0, got \["):
        diagnose_run(tmp_path, radii=(1e-2, bad))  # no checkpoint there: the radii are checked first
