"""What the commands share: the version line and a run config built from key=value overrides."""

from __future__ import annotations

import platform
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import flatwm
from flatwm.config import build, help_lines, parse_overrides


def _version_text() -> str:
    import torch

    return f"flatwm {flatwm.__version__} (torch {torch.__version__}, python {platform.python_version()})"


def _config(overrides: Sequence[str], command: str = "train"):  # noqa: ANN202 - an agent's config dataclass
    from flatwm.agents import agent_module
    from flatwm.train import checkpoint

    values = parse_overrides(overrides)
    agent = str(values.get("agent", "tdmpc2"))
    init = str(values.get("init", ""))
    if init and agent == "tdmpc2" and Path(init).is_file():
        values = with_official_keys(values, checkpoint.read(Path(init)), command)
    return build(agent_module(agent).Config, values)


MODEL_KEYS = ("model_size", "enc_dim", "mlp_dim", "latent_dim", "num_enc_layers", "num_q")


def with_official_keys(values: dict[str, Any], state: Mapping[str, Any], command: str) -> dict[str, Any]:
    """``values`` with what an official TD-MPC2 checkpoint's tensors fix (model size, episodic
    head, bins) where the command line did not say, and one line on stderr saying what was taken.
    A model key given on the command line keeps every model key the user's."""
    from flatwm.world_models.tdmpc2_official import is_official, model_keys

    if not is_official(state):
        return values
    found = model_keys(state)
    if any(k in values for k in MODEL_KEYS):
        found = {k: v for k, v in found.items() if k not in MODEL_KEYS}
    taken = {k: v for k, v in found.items() if k not in values}
    if taken:
        said = ", ".join(f"{k}={v}" for k, v in taken.items())
        print(f"flatwm {command}: from the checkpoint's tensors: {said}", file=sys.stderr)
    return {**values, **taken}


def _agent_help(overrides: Sequence[str]) -> str:
    from flatwm.agents import agent_module

    agent = str(parse_overrides([o for o in overrides if o.startswith("agent=")]).get("agent", "tdmpc2"))
    return f"keys for agent={agent} (key=value):\n" + "\n".join(help_lines(agent_module(agent).Config))
