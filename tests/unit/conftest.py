"""Devices for the SAM-replay tests: an accelerator emulated on the CPU, and CUDA where it exists."""

from __future__ import annotations

import pytest
import torch

from flatwm.rng import DEVICE_GENERATORS, DeviceGenerator


@pytest.fixture(params=["cpu-with-own-generator", "cuda"])
def replay_device(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> torch.device:
    """A device whose ops draw from a generator of its own while draws that name no device come
    from the CPU generator, as on CUDA. On the CPU this is emulated: the CPU device is given a
    second generator of its own (a real one), so a replay that rewinds only the device's
    generator misses the CPU draws, as it would on a GPU."""
    if request.param == "cuda":
        if not torch.cuda.is_available():
            pytest.skip("needs CUDA")
        return torch.device("cuda")
    own = torch.Generator().manual_seed(1234)
    monkeypatch.setitem(
        DEVICE_GENERATORS,
        "cpu",
        DeviceGenerator(lambda device: own.get_state(), lambda state, device: own.set_state(state)),
    )
    return torch.device("cpu")
