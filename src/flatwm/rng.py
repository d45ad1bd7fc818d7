"""Snapshots of torch's random generators, so that SAM's second pass draws what the first drew.

A pass on an accelerator draws from two generators: the device's (dropout masks, noise made on
the device) and the CPU's (whatever is drawn without naming a device: TD-MPC2's random pair of
Q-heads, TWISTER's crop boxes). A snapshot holds both, and a replay rewinds both.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class DeviceGenerator:
    """How to read and write the default generator of one type of device."""

    get_state: Callable[[torch.device], Tensor]
    set_state: Callable[[Tensor, torch.device], None]


# device type -> its own default generator; the CPU generator is part of every snapshot
DEVICE_GENERATORS: dict[str, DeviceGenerator] = {
    "cuda": DeviceGenerator(torch.cuda.get_rng_state, lambda state, device: torch.cuda.set_rng_state(state, device)),
}


@dataclass(frozen=True)
class RNGSnapshot:
    device: torch.device
    cpu: Tensor
    on_device: Tensor | None  # None where the device draws from the CPU generator


def rng_snapshot(device: torch.device) -> RNGSnapshot:
    """The state of every generator that a pass on ``device`` draws from."""
    own = DEVICE_GENERATORS.get(device.type)
    return RNGSnapshot(device, torch.get_rng_state(), None if own is None else own.get_state(device))


def _restore(state: RNGSnapshot) -> None:
    torch.set_rng_state(state.cpu)
    if state.on_device is not None:
        DEVICE_GENERATORS[state.device.type].set_state(state.on_device, state.device)


@contextmanager
def replayed(state: RNGSnapshot) -> Iterator[None]:
    """Run the body with every generator rewound to ``state`` (dropout masks, noise, choices are
    drawn again identically); afterwards each generator continues from where it was."""
    now = rng_snapshot(state.device)
    _restore(state)
    try:
        yield
    finally:
        _restore(now)
