"""Collecting fixed datasets of whole episodes (:mod:`flatwm.buffers.datasets` holds the format).

A dataset file (``torch.save``) holds ``task``, ``behaviour`` (a sentence saying what chose the
actions), ``seed``, ``source`` (the checkpoint or run it came from, if any) and ``episodes``:
each episode in the replay's layout (``obs``, ``action``, ``reward``, ``terminated``; the
reset entry first, with NaN action and reward). The offline study (:mod:`flatwm.train.offline`)
trains on them and the ``common`` diagnostic split is one of them.

Behaviours:

* ``random``: uniform random actions in ``[-1, 1]^action_dim`` from ``numpy.random.default_rng(seed)``;
* ``planner``: a TD-MPC2 checkpoint's agent acting as it acts in training (MPPI, or its policy
  prior with ``mpc=false``, exploration noise included), each action replaced by a uniform
  random one with probability ``random_prob`` (a mixture; MPPI warm-starts only from a plan made
  the step before, so after a uniform action it plans afresh);
* ``replay``: the episodes a TD-MPC2 run's checkpoint holds in its replay (what that run's
  planner and its random seeding steps collected), in the order stored.

A collection is kept episode by episode in ``<dataset>.pt.partial`` (the episodes so far and every
generator's state: the environment's, the actions' and torch's), so an interrupted one, run again
with the same settings, goes on from its last whole episode and ends with the file it would have
written uninterrupted. A partial file made with other settings is refused, never overwritten.
"""

from __future__ import annotations

import dataclasses
import math
import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from flatwm import __version__
from flatwm.buffers.datasets import dataset_path, entry, stack
from flatwm.config import ConfigError, at_least, check_ranges, choose, option, within
from flatwm.envs import make
from flatwm.train import checkpoint, preempt

BEHAVIOURS = ("random", "planner", "replay")
RANDOM = "uniform random actions in [-1, 1]^action_dim"


@dataclass
class CollectConfig:
    task: str = option("dmc/dog-run", "<suite>/<name> of the environment")
    behaviour: str = option("random", f"what chooses the actions: {', '.join(BEHAVIOURS)} (see flatwm.train.collect)")
    episodes: int = option(12, "whole episodes to collect (behaviour=replay: all the replay holds)")
    seed: int = option(0, "seed of the environment, the random actions and the planner's draws")
    source: str = option("", "behaviour=planner or replay: a TD-MPC2 checkpoint (.pt) or run directory")
    random_prob: float = option(0.0, "behaviour=planner: each action uniform random with this probability")
    data_dir: str = option("datasets", "where datasets go: <data_dir>/<suite>-<task>/<dataset>.pt")
    dataset: str = option("", "the dataset's name (default: the behaviour's)")
    env_import: str = option("", "modules to import before the environment is made (typed env.import=...)")
    progress: bool = option(True, "show a progress bar")

    def __post_init__(self) -> None:
        choose("behaviour", self.behaviour, BEHAVIOURS)
        check_ranges(self, {"episodes": at_least(1), "seed": within(0, 2**32 - 1), "random_prob": within(0, 1)})
        if self.behaviour != "random" and not self.source:
            raise ConfigError(f"behaviour={self.behaviour} needs source=<a TD-MPC2 checkpoint or run directory>")
        if self.behaviour == "random" and (self.source or self.random_prob):
            raise ConfigError("behaviour=random takes neither source nor random_prob (they are for planner/replay)")
        self.dataset = self.dataset or self.behaviour

    def path(self) -> Path:
        return dataset_path(Path(self.data_dir), self.task, self.dataset)


def _agent_from(source: Path, task: str) -> Any:
    """The TD-MPC2 agent of the checkpoint ``source`` (a file or a run directory), on the CPU."""
    from flatwm.agents import agent_module
    from flatwm.config import from_dict
    from flatwm.train import checkpoint

    path = source / checkpoint.CHECKPOINT if source.is_dir() else source
    state = checkpoint.load(path)
    saved = dict(state["config"])
    if saved.get("agent") != "tdmpc2":
        raise ValueError(f"behaviour=planner needs a TD-MPC2 checkpoint; {path} is agent={saved.get('agent')!r}")
    if saved.get("task") != task:
        raise ValueError(f"{path} was trained on task={saved.get('task')!r}, not on task={task!r}")
    module = agent_module("tdmpc2")
    # an offline run's checkpoint holds the TD-MPC2 config plus its own keys: the agent needs the former
    keys = {f.name for f in dataclasses.fields(module.Config)}
    cfg = from_dict(module.Config, {**{k: v for k, v in saved.items() if k in keys}, "device": "cpu"})
    env = make(task, 0)
    try:
        checkpoint.check_env_layout(state, env, path)
        agent = module.make_agent(cfg, env, torch.device("cpu"))
    finally:
        env.close()
    agent.load_state_dict(state["agent"])
    agent.model.eval()
    return agent, state


def collect(
    task: str,
    path: Path,
    episodes: int,
    seed: int = 0,
    behaviour: str = "random",
    source: str = "",
    random_prob: float = 0.0,
    env_import: str = "",
    tick: Any = None,
) -> dict[str, Any]:
    """Collect ``episodes`` whole episodes of ``task`` with ``behaviour`` (see the module's doc),
    the environment seeded with ``seed``, and write them to ``path``. An existing file is never
    overwritten. ``tick`` is called after each environment step."""
    if behaviour not in BEHAVIOURS:
        raise ValueError(f"behaviour must be one of {', '.join(BEHAVIOURS)}, got {behaviour!r}")
    if not (isinstance(episodes, int) and episodes >= 1) and behaviour != "replay":
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    if not 0.0 <= random_prob <= 1.0:
        raise ValueError(f"random_prob must be in [0, 1], got {random_prob!r}")
    if behaviour != "random" and not source:
        raise ValueError(f"behaviour={behaviour} needs source=<a TD-MPC2 checkpoint or run directory>")
    if path.exists():
        raise FileExistsError(f"{path} already holds a dataset; remove it or choose another dataset=NAME")
    agent = None
    if behaviour == "replay":
        _, state = _agent_from(Path(source), task)
        if state.get("buffer") is None or "episodes" not in state["buffer"]:
            raise ValueError(f"{source}'s checkpoint holds no episode replay (trained with save_buffer=false?)")
        out = [dict(ep) for ep in state["buffer"]["episodes"]]
        what = f"the replay of the TD-MPC2 run {source}: its random seeding steps, then its planner in training mode"
    else:
        if behaviour == "planner":
            agent, _ = _agent_from(Path(source), task)
            torch.manual_seed(seed)  # the planner's own draws
        what = RANDOM if behaviour == "random" else _planner_text(agent, source, random_prob)
        where = str(Path(source).resolve()) if source else ""  # however the source is spelled
        settings = {"task": task, "kind": behaviour, "seed": seed, "source": where, "random_prob": random_prob}
        out = _roll(task, episodes, seed, agent, random_prob, env_import, tick, _Partial(path, settings))
    data = {
        "task": task,
        "behaviour": what,
        "kind": behaviour,
        "seed": seed,
        "source": source,
        "random_prob": random_prob,
        "episodes": out,
        "flatwm": __version__,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    checkpoint.save(path, data, what="dataset")
    partial_path(path).unlink(missing_ok=True)  # the collection is whole now
    return data


def _planner_text(agent: Any, source: str, random_prob: float) -> str:
    how = "MPPI" if agent.cfg.mpc else "its policy prior"
    mix = f", each action uniform random with probability {random_prob:g}" if random_prob > 0 else ""
    return f"the TD-MPC2 checkpoint {source} acting with {how} in training mode (exploration on){mix}"


class _Partial:
    """The episodes collected so far and the generators' states after them, in ``<path>.partial``."""

    def __init__(self, path: Path, settings: dict[str, Any]) -> None:
        self.path = partial_path(path)
        self.settings = settings

    def load(self) -> dict[str, Any] | None:
        if not self.path.exists():
            return None
        state = torch.load(self.path, weights_only=False)
        for key, want in self.settings.items():
            if state["settings"].get(key) != want:
                raise ValueError(
                    f"{self.path} holds {len(state['episodes'])} episodes collected with {key}="
                    f"{state['settings'].get(key)!r}, not {key}={want!r}: run with its settings to go on, "
                    "or remove it to start afresh"
                )
        return state

    def save(self, episodes: list[dict[str, Tensor]], env: Any, rng: np.random.Generator) -> None:
        state = {
            "settings": self.settings,
            "episodes": episodes,
            "env_rng": env.rng_state(),
            "rng": rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
        }
        self.path.parent.mkdir(parents=True, exist_ok=True)
        checkpoint.save(self.path, state, what="collection's file of whole episodes")


def partial_path(path: Path) -> Path:
    """Where an unfinished collection of the dataset ``path`` keeps its whole episodes."""
    return path.with_name(path.name + ".partial")


def _roll(
    task: str,
    episodes: int,
    seed: int,
    agent: Any,
    random_prob: float,
    env_import: str,
    tick: Any,
    partial: _Partial,
) -> list[dict[str, Tensor]]:
    env = make(task, seed, env_import)
    rng = np.random.default_rng(seed)
    out: list[dict[str, Tensor]] = []
    guard = preempt.PreemptionGuard([signal.SIGTERM, signal.SIGUSR1])
    guard.__enter__()
    try:
        state = partial.load()
        if state is not None:
            out = state["episodes"][:episodes]
            env.set_rng_state(state["env_rng"])
            rng.bit_generator.state = state["rng"]
            torch.set_rng_state(state["torch_rng"])
        for _ in range(len(out), episodes):
            obs, done = env.reset(), False
            entries = [entry(obs, torch.full((env.action_dim,), math.nan), math.nan, math.nan)]
            planned_last = False
            while not done:
                uniform = torch.from_numpy(rng.uniform(-1.0, 1.0, env.action_dim).astype(np.float32))
                if agent is None or rng.random() < random_prob:
                    action, planned_last = uniform, False
                else:
                    # MPPI warm-starts from its plan one step before; after a uniform action (or
                    # at an episode's start) there is none, so it starts afresh
                    action = agent.act(obs, t0=not planned_last, eval_mode=False)
                    planned_last = True
                if guard.requested:  # the whole episodes so far are in the partial file: the rest resumes
                    raise preempt.Preempted(guard.requested, len(out), partial.path, "whole episode")
                obs, reward, done, info = env.step(action)
                entries.append(entry(obs, action, reward, info.get("terminated", 0.0)))
                if tick is not None:
                    tick()
            out.append(stack(entries))
            if len(out) < episodes:
                partial.save(out, env, rng)
    finally:
        guard.__exit__()
        env.close()
    return out
