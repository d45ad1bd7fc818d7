"""Agents by name. Each module offers ``Config`` (its dataclass), ``make_agent(cfg, env, device)``,
``LOOP`` (the training loop it needs, by name: ``episodes`` or ``stream``; ``flatwm.train.run``
builds it, so agents never import the training layer), ``replay(cfg, state)`` (a batch sampler
over a checkpoint's replay) and ``describe(cfg, env)``; modules are imported only when asked for."""

from __future__ import annotations

import difflib
import importlib
from types import ModuleType

AGENTS = {"tdmpc2": "flatwm.agents.tdmpc2", "twister": "flatwm.agents.twister"}


def agent_module(name: str) -> ModuleType:
    if name not in AGENTS:
        near = difflib.get_close_matches(name, list(AGENTS), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise ValueError(f"unknown agent {name!r}{hint}; agents: {', '.join(AGENTS)}")
    return importlib.import_module(AGENTS[name])
