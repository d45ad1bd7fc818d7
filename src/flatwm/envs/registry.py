"""Task names ``<suite>/<name>`` -> environments; each suite's module is imported only when used."""

from __future__ import annotations

import difflib
import importlib
from dataclasses import dataclass

from flatwm.envs.base import Env


@dataclass(frozen=True)
class Suite:
    module: str
    extra: str
    what: str


SUITES: dict[str, Suite] = {
    "dmc": Suite("flatwm.envs.dmc", "dmc", "DeepMind Control Suite, e.g. dmc/dog-run"),
    "atari": Suite("flatwm.envs.atari", "atari", "the 26 Atari-100k games as TWISTER plays them, e.g. atari/Pong"),
    "humanoidbench": Suite(
        "flatwm.envs.humanoidbench",
        "humanoid",
        "a HumanoidBench-style suite on H1 (+ Shadow hands), e.g. humanoidbench/h1hand-walk",
    ),
    "gym": Suite("flatwm.envs.gym", "gym", "any Gymnasium environment with a Box action space, e.g. gym/Pendulum-v1"),
}


def _split(task: str) -> tuple[str, str]:
    suite, sep, name = task.partition("/")
    if not sep or not name:
        raise ValueError(f"a task is '<suite>/<name>' with suite in {sorted(SUITES)}, got {task!r}")
    if suite not in SUITES:
        near = difflib.get_close_matches(suite, list(SUITES), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise ValueError(f"unknown suite {suite!r} in task {task!r}{hint}; suites: {', '.join(sorted(SUITES))}")
    return suite, name


def _module(suite: str):  # noqa: ANN202 - a suite module
    spec = SUITES[suite]
    try:
        return importlib.import_module(spec.module)
    except ImportError as err:
        raise ImportError(
            f"the {suite!r} suite needs packages that are not installed ({err.name or err}); "
            f"install them with: pip install 'flatwm[{spec.extra}]'"
        ) from err


def task_names(suite: str) -> list[str]:
    """The task names a suite knows (``<suite>/<name>``)."""
    _split(f"{suite}/x")
    return [f"{suite}/{n}" for n in _module(suite).task_names()]


def import_modules(modules: str) -> None:
    """Import each of the comma-separated ``modules``: packages that register environments on import
    (``humanoid_bench`` registers the official HumanoidBench ids with Gymnasium)."""
    for module in (m.strip() for m in modules.split(",")):
        if not module:
            continue
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise ImportError(
                f"env.import={modules!r}: cannot import {module!r} ({err}); install the package that provides it, "
                "or leave env.import empty"
            ) from err


# up to this many valid names are listed in an unknown task's error (gym's registry is larger)
LISTED_NAMES = 100


def check_task(task: str) -> None:
    """Refuse a task its suite does not know, naming the close ones and the valid ones."""
    suite, name = _split(task)
    known = _module(suite).task_names()
    if known and name not in known:
        near = difflib.get_close_matches(name, known, n=3, cutoff=0.4)
        hint = f"; did you mean {', '.join(f'{suite}/{n}' for n in near)}?" if near else ""
        valid = (
            f"{suite} tasks: {', '.join(known)}"
            if len(known) <= LISTED_NAMES
            else f"{len(known)} {suite} tasks; see flatwm.envs.task_names({suite!r})"
        )
        raise ValueError(f"unknown task {task!r}{hint} ({valid})")


def make(task: str, seed: int, imports: str = "") -> Env:
    """The environment ``task`` seeded with ``seed``, after importing the comma-separated ``imports``."""
    import_modules(imports)
    check_task(task)
    suite, name = _split(task)
    return _module(suite).make(name, seed)
