"""Sweep specs: a YAML grid of tasks x seeds x variants x (any key) -> runs with stable ids.

    name: cpu-mini
    command: train                  # or offline: the fixed-dataset study (flatwm offline)
    agent: tdmpc2
    tasks: [dmc/cartpole-swingup, dmc/reacher-easy]
    seeds: [1, 2, 3]
    variants:                       # a name and its overrides
      - {name: tdmpc2, overrides: {sam.rho: 0.0}}
      - {name: tdmpc2_sam, overrides: {sam.rho: 2.5e-5}}
    grid: {model_size: [1]}         # optional: the product over any keys
    overrides: {steps: 20000}       # the budget, for every run
    continues: offline              # optional, offline specs: start each run from the matching
                                    # run of this spec (same --out) with a smaller budget

A run's id is a hash of its resolved config (less the keys that do not change its result:
where it writes, devices, threads, progress, resume; and keys added since sweeps had run, while at
their defaults: ``NEUTRAL_DEFAULTS``), so the same run gets the same id whatever the spec's order,
and a changed setting gets a new one.

With ``continues: <spec name>`` an offline spec raises another's budget without redoing it: a run
not yet started begins as a copy of the run of that spec whose config is its own but for fewer
``updates`` (its checkpoint included), and goes on from there (``flatwm.train.offline``).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from flatwm.agents import agent_module
from flatwm.config import ConfigError, build, to_dict

# settings that say where or how fast a run goes, not what it computes
NOT_IN_ID = (
    "run_dir",
    "resume",
    "progress",
    "device",
    "threads",
    "enable_wandb",
    "wandb_project",
    "wandb_entity",
    "exp_name",
    "save_video",
)
# keys that came into the configs after sweeps had run, left out of a run's id while they hold
# these defaults: a sweep started before a key existed keeps its run ids (and so resumes), and a
# run that sets the key gets an id of its own
NEUTRAL_DEFAULTS: dict[str, Any] = {"final_eval_episodes": 0}
SPEC_KEYS = {"name", "command", "agent", "tasks", "seeds", "variants", "grid", "overrides", "continues"}
# what a run of the spec is: online training (``flatwm train``) or the offline study (``flatwm offline``)
SPEC_COMMANDS = ("train", "offline")


def config_class(command: str, agent: str) -> type:
    if command == "offline":
        if agent != "tdmpc2":
            raise ConfigError(f"command: offline trains TD-MPC2's world model; got agent: {agent}")
        from flatwm.train.offline import OfflineConfig

        return OfflineConfig
    return agent_module(agent).Config


@dataclass(frozen=True)
class Run:
    id: str
    spec: str
    task: str
    seed: int
    variant: str
    grid: dict[str, Any]
    overrides: dict[str, Any]  # everything to pass to the agent's config, run_dir included
    run_dir: Path
    command: str = "train"
    continues: Path | None = None  # where the runs it may start from are (the same cell of another spec)

    def config(self) -> Any:
        return build(config_class(self.command, self.overrides["agent"]), self.overrides)

    def budget(self) -> int:
        """Its length: environment steps (train) or updates (offline)."""
        cfg = self.config()
        return int(cfg.updates if self.command == "offline" else cfg.steps)

    def label(self) -> str:
        extra = ",".join(f"{k}={v}" for k, v in self.grid.items())
        return f"{self.task} {self.variant}{' ' + extra if extra else ''} seed={self.seed}"


def run_id(cfg: Any) -> str:
    resolved = {
        k: v
        for k, v in to_dict(cfg).items()
        if k not in NOT_IN_ID and not (k in NEUTRAL_DEFAULTS and v == NEUTRAL_DEFAULTS[k])
    }
    return hashlib.sha256(json.dumps(resolved, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _as_list(spec: Mapping[str, Any], key: str) -> list[Any]:
    value = spec.get(key)
    if not isinstance(value, list) or not value:
        raise ConfigError(f"sweep spec needs '{key}' as a non-empty list, got {value!r}")
    return value


def load_spec(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise FileNotFoundError(f"no sweep spec at {path}")
    if path.is_dir():
        raise ConfigError(f"{path} is a directory; expected a sweep spec file (YAML), e.g. experiments/cpu-mini.yaml")
    try:
        spec = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark else str(path)
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise ConfigError(f"{where}: the sweep spec is not valid YAML: {problem}") from None
    except OmegaConfBaseException as err:  # an interpolation ${...} that resolves to nothing
        raise ConfigError(f"{path}: {str(err).splitlines()[0]}") from None
    if not isinstance(spec, dict):
        raise ConfigError(f"{path} must hold a mapping with keys {sorted(SPEC_KEYS)}")
    spec.setdefault("name", path.stem)
    return spec


def _dir_name(what: str, value: str) -> str:
    """``value`` as one directory below ``--out``: a name with a path separator, or ``.`` or
    ``..``, would put runs elsewhere (``name: ../../x``)."""
    if value in ("", ".", "..") or "/" in value or os.sep in value or "\0" in value:
        raise ConfigError(
            f"sweep spec {what} {value!r} is not a plain directory name (no '/', not '.' or '..'): "
            "its runs would be written outside --out"
        )
    return value


def check_tasks(runs: list[Run]) -> list[str]:
    """Refuse a task whose suite or name is unknown, naming the valid ones, after importing the
    run's ``env_import`` modules as its worker will (they may register the task); returns a note for
    each suite whose packages, or module, cannot be imported here (its names cannot be checked)."""
    from flatwm.envs.registry import check_task, import_modules

    notes: dict[str, str] = {}
    for task, imports in sorted({(r.task, str(r.overrides.get("env_import", ""))) for r in runs}):
        try:
            import_modules(imports)
            check_task(task)
        except ImportError as err:
            notes.setdefault(task.partition("/")[0], f"tasks not checked: {err}")
    return list(notes.values())


def expand(spec: Mapping[str, Any], out: Path) -> list[Run]:
    """Every run of a spec, its config built (so a bad key fails here, naming the run)."""
    unknown = set(spec) - SPEC_KEYS
    if unknown:
        raise ConfigError(f"unknown sweep spec keys {sorted(unknown)}; a spec has {sorted(SPEC_KEYS)}")
    name, agent = str(spec["name"]), str(spec.get("agent", "tdmpc2"))
    command = str(spec.get("command", "train"))
    if command not in SPEC_COMMANDS:
        raise ConfigError(f"sweep spec command must be one of {', '.join(SPEC_COMMANDS)}, got {command!r}")
    cls = config_class(command, agent)
    variants = spec.get("variants") or [{"name": "default", "overrides": {}}]
    for v in variants:
        if (
            not isinstance(v, Mapping)
            or "name" not in v
            or set(v) - {"name", "overrides"}
            or not isinstance(v.get("overrides") or {}, Mapping)
        ):
            raise ConfigError(f"each variant is {{name: ..., overrides: {{...}}}}, got {v!r}")
    names = [_dir_name("variant name", str(v["name"])) for v in variants]
    if len(set(names)) != len(names):
        raise ConfigError(f"variant names must be unique, got {names}")
    for key in ("grid", "overrides"):
        if not isinstance(spec.get(key) or {}, Mapping):
            raise ConfigError(f"sweep spec '{key}' must be a mapping of key: value, got {spec[key]!r}")
    grid = dict(spec.get("grid") or {})
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"grid key {key!r} needs a non-empty list of values, got {values!r}")
    budget = dict(spec.get("overrides") or {})
    continues = spec.get("continues")
    if continues is not None:
        if command != "offline":
            raise ConfigError(f"continues: applies to offline specs (command: offline), not to command: {command}")
        continues = _dir_name("continues", str(continues))
    runs: list[Run] = []
    tasks = _as_list(spec, "tasks")
    for task in tasks:
        if not isinstance(task, str):
            raise ConfigError(f"sweep spec tasks are names such as dmc/walker-walk, got {task!r}")
    for task, seed, variant in itertools.product(tasks, _as_list(spec, "seeds"), variants):
        for point in itertools.product(*grid.values()) if grid else [()]:
            cell = dict(zip(grid, point))
            overrides = {
                "agent": agent,
                **budget,
                **cell,
                **dict(variant.get("overrides") or {}),
                "task": task,
                "seed": seed,
            }
            label = f"{task} {variant['name']} {cell} seed={seed}"
            try:
                cfg = build(cls, overrides)
            except ConfigError as err:
                raise ConfigError(f"run {label}: {err}") from None
            rid = run_id(cfg)
            cell_dir = _dir_name("grid point", "-".join(f"{k}={v}" for k, v in cell.items()) or "_")
            parts = [_dir_name("name", name), _dir_name("task", task.replace("/", "-")), str(variant["name"]), cell_dir]
            run_dir = out.joinpath(*parts, f"seed{seed}-{rid}")
            source = out.joinpath(continues, *parts[1:]) if continues else None
            runs.append(
                Run(
                    rid,
                    name,
                    task,
                    int(seed),
                    variant["name"],
                    cell,
                    {**overrides, "run_dir": str(run_dir)},
                    run_dir,
                    command,
                    source,
                )
            )
    ids = [r.id for r in runs]
    if len(set(ids)) != len(ids):
        dupes = sorted({r.label() for r in runs if ids.count(r.id) > 1})
        raise ConfigError(f"the spec yields identical runs (same resolved config): {dupes}")
    return runs


def continued_run(run: Run) -> Path:
    """The run ``run`` starts from (its spec ``continues`` another): the one in ``run.continues``
    with ``run``'s seed whose config is ``run``'s but for as many ``updates`` or fewer, and the
    most of them; it must hold its checkpoint."""
    from flatwm.train import checkpoint

    assert run.continues is not None
    cfg = run.config()
    given, defaults = to_dict(cfg), type(cfg).defaults()
    found: list[tuple[int, Path]] = []
    for candidate in sorted(run.continues.glob(f"seed{run.seed}-*")):
        try:
            saved = json.loads((candidate / "config.json").read_text())
        except (OSError, ValueError):
            continue  # not a run, or one that never started
        same = not checkpoint.config_changes(saved, given, defaults, (*NOT_IN_ID, "updates"))
        if same and int(saved["updates"]) <= cfg.updates:
            found.append((int(saved["updates"]), candidate))
    if not found:
        raise ConfigError(
            f"run {run.label()} continues {run.continues}, but no run there has its config with updates <= "
            f"{cfg.updates}; run that spec first, or remove continues: from this one"
        )
    source = max(found)[1]
    if not (source / checkpoint.CHECKPOINT).exists():
        raise ConfigError(
            f"run {run.label()} would continue {source}, which holds no {checkpoint.CHECKPOINT} "
            "(a run kept without it, as a committed study is, cannot go on)"
        )
    return source
