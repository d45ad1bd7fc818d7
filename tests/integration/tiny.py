"""A TD-MPC2 small enough to train in seconds, for the integration tests (a module of its own
name: the unit tests' conftest would shadow one imported from ``conftest``), and a short-episode
Gymnasium task for the tests that are about the training loop rather than an environment, and
the suites' own environments with their episodes cut short."""

import csv
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

# the columns of a run's logs that are wall times: they differ between two runs of one config
CLOCK = frozenset({"elapsed_time", "steps_per_second", "eval_seconds", "time/world_model_s", "time/actor_critic_s"})


def rows(path: Path) -> list[dict[str, str]]:
    """A run log's rows without its wall-time columns: equal for two runs that computed the same."""
    with path.open(newline="") as f:
        return [{k: v for k, v in row.items() if k not in CLOCK} for row in csv.DictReader(f)]


def assert_same_run(cut: Path, whole: Path, parts: tuple[str, ...]) -> None:
    """The run in ``cut`` ended as the one in ``whole``: its logs row for row, and the final weights
    of each of the agent's ``parts`` (its checkpoint's ``agent`` entries) equal bit for bit."""
    import torch

    from flatwm.train import checkpoint

    for name in ("eval.csv", "train.csv", "value_error.csv"):
        assert rows(cut / name) == rows(whole / name), name
    wa = checkpoint.load(whole / checkpoint.CHECKPOINT)["agent"]
    wb = checkpoint.load(cut / checkpoint.CHECKPOINT)["agent"]
    for part in parts:
        assert all(torch.equal(wa[part][k], wb[part][k]) for k in wa[part]), part


def run_config(cls: type, base: dict[str, Any], run_dir: Path | str, **overrides: object) -> Any:
    """The run config ``cls`` of ``base`` writing to ``run_dir``, with ``overrides``."""
    from flatwm.config import build

    return build(cls, {**base, "run_dir": str(run_dir), **overrides})


# model_size 1 narrowed, MPPI and batches shrunk; seeding one 500-step episode, as few as training allows
TINY_TDMPC2 = {
    "model_size": 1,
    "latent_dim": 16,
    "mlp_dim": 32,
    "enc_dim": 32,
    "num_samples": 32,
    "num_elites": 4,
    "num_pi_trajs": 4,
    "iterations": 1,
    "batch_size": 16,
    "seed_steps": 500,
    "steps": 1000,
    "progress": False,
}

# Gymnasium's Pendulum (the real simulator) cut at 50 steps: the seeding, and so the pretraining
# burst, of a run shrink with the episode. Registered when this module is imported, so a sweep's
# worker processes get it through ``env.import=tiny`` (tests/integration is on their sys.path:
# spawned workers inherit the parent's; Ray's need PYTHONPATH).
SHORT_EPISODE = 50
SHORT_TASK = "gym/FlatwmShortPendulum-v0"
try:
    import gymnasium
except ImportError:  # the tests that use it skip without gymnasium
    pass
else:
    if SHORT_TASK.removeprefix("gym/") not in gymnasium.envs.registry:
        gymnasium.register(
            id=SHORT_TASK.removeprefix("gym/"),
            entry_point="gymnasium.envs.classic_control.pendulum:PendulumEnv",
            max_episode_steps=SHORT_EPISODE,
        )
# seeding one 50-step episode: 50 random steps, a burst of 50 updates, then one update per step
TINY_SHORT = {**TINY_TDMPC2, "task": SHORT_TASK, "env_import": "tiny", "seed_steps": SHORT_EPISODE, "steps": 150}


@contextmanager
def episodes_cut_at(suite: str, steps: int) -> Iterator[None]:
    """The ``suite``'s real environments, with each episode cut at ``steps`` decisions (a time
    limit, as at the end of a full episode): the seeding, the pretraining burst and each
    evaluation of a run shrink with it, and nothing else changes."""
    import pytest  # here: a sweep's workers import this module for its task

    with pytest.MonkeyPatch.context() as patch:
        if suite == "atari":
            from flatwm.envs import atari

            frames = steps * atari.FRAME_SKIP
            patch.setattr(atari, "make", lambda name, seed: atari.AtariEnv(name, seed, max_frames=frames))
        else:
            module = {"dmc": "flatwm.envs.dmc", "humanoidbench": "flatwm.envs.humanoidbench.env"}[suite]
            patch.setattr(f"{module}.EPISODE_STEPS", steps)
        yield
