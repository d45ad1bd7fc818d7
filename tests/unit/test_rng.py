"""SAM's replay of a pass's random draws: every generator the pass uses is rewound, then restored."""

from __future__ import annotations

import torch

from flatwm.rng import replayed, rng_snapshot


def draws(device: torch.device) -> list[torch.Tensor]:
    """What a pass draws: noise on the device, and a choice made without naming a device."""
    return [torch.randn(4, device=device), torch.randperm(10), torch.rand(3)]


def test_replay_rewinds_every_generator_and_restores_them_after(replay_device: torch.device) -> None:
    start = rng_snapshot(replay_device)
    first = draws(replay_device)
    end = rng_snapshot(replay_device)
    with replayed(start):
        again = draws(replay_device)
        end_again = rng_snapshot(replay_device)
    assert all(torch.equal(a, b) for a, b in zip(first, again))
    assert torch.equal(end.cpu, end_again.cpu)
    # afterwards each generator continues from where it was, not from the replay's end
    after = rng_snapshot(replay_device)
    assert torch.equal(after.cpu, end.cpu)
    if end.on_device is not None:
        assert torch.equal(after.on_device, end.on_device)
    assert not torch.equal(draws(replay_device)[1], first[1])


def test_replay_restores_the_generators_when_the_body_raises(replay_device: torch.device) -> None:
    before = rng_snapshot(replay_device)
    start = rng_snapshot(replay_device)
    draws(replay_device)
    mid = rng_snapshot(replay_device)
    try:
        with replayed(start):
            draws(replay_device)
            raise RuntimeError("stop")
    except RuntimeError:
        pass
    assert torch.equal(rng_snapshot(replay_device).cpu, mid.cpu) and not torch.equal(mid.cpu, before.cpu)
