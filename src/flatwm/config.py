"""Typed configs: dataclasses with help strings, filled from ``key=value`` overrides.

Overrides use dotted keys for nested sections (``sam.rho=2.5e-5``) and YAML values
(``resume=true``, ``seed=3``). Unknown keys and ill-typed values are refused with the nearest
valid names, before anything runs.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import math
import signal
import typing
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from typing import Any, ClassVar, TypeVar

from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException, ValidationError

T = TypeVar("T")


class ConfigError(ValueError):
    """A bad key or value in a config override."""


def option(default: Any, help: str, **kwargs: Any) -> Any:
    """A dataclass field with a help string (shown by ``flatwm train --help``)."""
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: default, metadata={"help": help}, **kwargs)
    if dataclasses.is_dataclass(default):
        return dataclasses.field(
            default_factory=lambda: dataclasses.replace(default), metadata={"help": help}, **kwargs
        )
    return dataclasses.field(default=default, metadata={"help": help}, **kwargs)


# ``import`` is a Python keyword, so the key users type as ``env.import=`` is stored as ``env_import``
KEY_SPELLINGS = {"env.import": "env_import"}


def parse_overrides(args: Iterable[str]) -> dict[str, Any]:
    """``["a=1", "sam.rho=1e-3"]`` -> ``{"a": 1, "sam.rho": 0.001}`` (values parsed as YAML)."""
    out: dict[str, Any] = {}
    for arg in args:
        key, sep, value = arg.partition("=")
        if not sep or not key:
            raise ConfigError(f"expected key=value, got {arg!r}")
        key = KEY_SPELLINGS.get(key.strip(), key.strip())
        try:
            out[key] = OmegaConf.from_dotlist([f"v={value}"])["v"] if value != "" else ""
        except OmegaConfBaseException as err:  # e.g. ${...}, which names nothing here
            raise ConfigError(f"cannot read {arg!r}: {str(err).splitlines()[0]}") from None
    return out


def _sections(cls: type) -> list[tuple[str, Any]]:
    """``(name, type)`` of each field, with string annotations resolved."""
    hints = typing.get_type_hints(cls)
    return [(f.name, hints[f.name]) for f in dataclasses.fields(cls)]


def flat_keys(cls: type, prefix: str = "") -> list[str]:
    """Every settable key, nested sections flattened with dots."""
    keys: list[str] = []
    for name, kind in _sections(cls):
        if dataclasses.is_dataclass(kind):
            keys += flat_keys(kind, prefix + name + ".")
        else:
            keys.append(prefix + name)
    return keys


@functools.cache
def _schema(cls: type) -> Any:
    """``cls``'s OmegaConf schema, made once per class (a sweep builds hundreds of configs); read
    only: merging copies it, and a build without overrides only converts it to an object."""
    return OmegaConf.structured(cls)


def build(cls: type[T], overrides: Mapping[str, Any], base: Mapping[str, Any] | None = None) -> T:
    """An instance of the dataclass ``cls``: defaults, then ``base`` (e.g. a preset), then ``overrides``."""
    valid = flat_keys(cls)
    for key in [*(base or {}), *overrides]:
        if key not in valid:
            near = difflib.get_close_matches(key, valid, n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(near)}?" if near else f"; valid keys: {', '.join(valid)}"
            raise ConfigError(f"unknown config key {key!r} for {cls.__name__}{hint}")
    schema = _schema(cls)
    try:
        for layer in (base or {}), overrides:
            if layer:
                schema = OmegaConf.merge(schema, OmegaConf.from_dotlist([f"{k}={_yaml(v)}" for k, v in layer.items()]))
        return OmegaConf.to_object(schema)  # type: ignore[return-value]
    except (ValidationError, ConfigKeyError) as err:
        key = str(err.full_key).split("[", 1)[0]  # keep_checkpoints[1]: the list's key
        given = {**(base or {}), **overrides}.get(key, "?")
        expected = _type_name(key_type(cls, key))
        raise ConfigError(f"bad value for {key!r}: {given!r} is not {expected}") from None
    except OmegaConfBaseException as err:  # e.g. an interpolation ${...} that resolves to nothing
        raise ConfigError(str(err).splitlines()[0]) from None


def key_type(cls: type, key: str) -> Any:
    """The declared type of the dotted ``key`` of ``cls`` (None where it has none)."""
    head, _, rest = key.partition(".")
    kind = dict(_sections(cls)).get(head)
    return key_type(kind, rest) if rest and dataclasses.is_dataclass(kind) else kind


def _type_name(kind: Any) -> str:
    if typing.get_origin(kind) in (list, tuple):
        (item, *_) = typing.get_args(kind) or (Any,)
        return f"a list of {getattr(item, '__name__', item)} (e.g. [1, 2])"
    names = {int: "an int", float: "a number", bool: "true or false", str: "a string"}
    return names.get(kind, f"a {getattr(kind, '__name__', kind)}")


def _yaml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, str):
        return json.dumps(value)  # quoted: '' stays a string, not null
    return str(value)


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def from_dict(cls: type[T], data: Mapping[str, Any]) -> T:
    """Rebuild a config saved with :func:`to_dict` (unknown keys refused as in :func:`build`)."""
    flat: dict[str, Any] = {}

    def walk(d: Mapping[str, Any], prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, Mapping):
                walk(v, prefix + k + ".")
            else:
                flat[prefix + k] = v

    walk(data, "")
    return build(cls, flat)


def help_lines(cls: type, prefix: str = "", defaults: Any = None, skip: Collection[str] = ()) -> list[str]:
    """``key (type, default): help`` for every field but ``skip``'s, nested sections flattened with dots.
    The defaults shown are the declared ones (before ``__post_init__`` resolves -1 and the like); a
    section's come from its parent's field (``TDMPC2Config.sam`` declares ``rho=-1``, not SAMConfig's 0)."""
    lines = []
    for f, (name, kind) in zip(dataclasses.fields(cls), _sections(cls)):
        if prefix + name in skip:
            continue
        if defaults is not None:
            default = getattr(defaults, name)
        else:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        if dataclasses.is_dataclass(kind):
            lines += help_lines(kind, prefix + name + ".", default, skip)
            continue
        kind_name = getattr(kind, "__name__", str(kind))
        lines.append(f"  {prefix + name} ({kind_name}, default {default!r}): {f.metadata.get('help', '')}")
    return lines


# a range rule: (accepts the value, what is accepted, in words)
Rule = tuple[Callable[[Any], bool], str]


def at_least(low: float) -> Rule:
    return (lambda v: v >= low, f">= {low}")


def above(low: float) -> Rule:
    return (lambda v: v > low, f"> {low}")


def within(low: float, high: float) -> Rule:
    return (lambda v: low <= v <= high, f"in [{low}, {high}]")


def at_least_or_auto(low: int) -> Rule:
    return (lambda v: v == -1 or v >= low, f">= {low}, or -1 (the default)")


def check_value(name: str, value: Any, rule: Rule, integer: bool = False) -> None:
    """Refuse ``value`` (of ``name``, as the user spells it) where it breaks ``rule``; floats must
    be finite, and with ``integer`` it must be an int (not a bool)."""
    accepts, accepted = rule
    if integer and (isinstance(value, bool) or not isinstance(value, int)):
        raise ConfigError(f"{name} must be an integer {accepted}, got {value!r}")
    if (isinstance(value, float) and not math.isfinite(value)) or not accepts(value):
        raise ConfigError(f"{name} must be {'an integer ' if integer else ''}{accepted}, got {value!r}")


def check_ranges(cfg: Any, rules: Mapping[str, Rule]) -> None:
    """Refuse the first key whose value breaks its rule; floats must be finite."""
    for key, rule in rules.items():
        check_value(key, getattr(cfg, key), rule)


def parse_signals(value: str, name: str = "preempt_signal") -> list[signal.Signals]:
    """SIGTERM and the signals ``value`` names (comma-separated, with or without SIG: ``USR1``,
    ``SIGUSR2``); refused, naming it, when one is not a signal a process can catch."""
    out = [signal.SIGTERM]
    for part in (p.strip().upper() for p in value.split(",")):
        if not part:
            continue
        full = part if part.startswith("SIG") else f"SIG{part}"
        if full not in signal.Signals.__members__ or full in ("SIGKILL", "SIGSTOP"):
            raise ConfigError(f"{name} must name signals a process can catch (e.g. SIGUSR1, SIGUSR2), got {part!r}")
        if signal.Signals[full] not in out:
            out.append(signal.Signals[full])
    return out


def choose(name: str, value: str, allowed: Sequence[str]) -> str:
    """Refuse ``value`` unless it is one of ``allowed``, naming the nearest."""
    if value not in allowed:
        near = difflib.get_close_matches(str(value), list(allowed), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise ConfigError(f"{name} must be one of {list(allowed)}, got {value!r}{hint}")
    return value


@dataclasses.dataclass
class RunConfig:
    """What every training run has, whatever the agent."""

    agent: str = option("tdmpc2", "which agent to train")
    task: str = option("dmc/dog-run", "<suite>/<name>, e.g. dmc/dog-run, gym/Pendulum-v1")
    env_import: str = option(
        "",
        "modules to import before the environment is made, comma-separated (typed env.import=...), "
        "e.g. humanoid_bench to register the official HumanoidBench ids for task=gym/h1hand-walk-v0",
    )
    seed: int = option(1, "random seed (environment, weights, replay, planning)")
    steps: int = option(10_000_000, "environment steps (agent decisions) to train for")
    eval_freq: int = option(50_000, "evaluate every this many steps (at the next episode boundary)")
    eval_episodes: int = option(10, "episodes per evaluation")
    final_eval_episodes: int = option(
        0,
        "episodes of the evaluation at the last step (a cheap learning curve, a precise final return); 0: eval_episodes",
    )
    save_video: bool = option(
        False, "write each evaluation's first episode to <run_dir>/videos/step_<N>.mp4 (dmc, atari, humanoidbench)"
    )
    exp_name: str = option("default", "experiment name, part of the default run directory")
    run_dir: str = option("", "where the run writes everything; default runs/<agent>/<task>/<seed>/<exp_name>")
    checkpoint_freq: int = option(
        100_000, "checkpoint every this many steps (at episode boundaries); 0: only at the end"
    )
    keep_checkpoints: list[int] = option(
        [],
        "steps at which a copy of the checkpoint is kept as checkpoint_<step>.pt (written at the first checkpoint "
        "point at or after each: an episode boundary for TD-MPC2), e.g. to diagnose training at several points "
        "(flatwm diagnose --checkpoint checkpoint_<step>.pt)",
    )
    save_buffer: bool = option(True, "include the replay buffer in checkpoints (needed for an exact resume)")
    resume: bool = option(False, "continue the run in run_dir from its last checkpoint")
    device: str = option("auto", "auto (cuda when available), cpu, cuda or cuda:N")
    threads: int = option(
        0,
        "torch intra-op threads; 0 leaves torch's default; -1 follows the cores other processes leave free "
        "(rechecked every 10 s: faster on a shared machine, but runs are then not bit-identical to each other)",
    )
    cpu_kernels: bool = option(
        True,
        "the fused LayerNorm -> Mish / SimNorm CPU kernels (float32 on the CPU); false: the eager blocks, "
        "equal to float32 rounding and slower (so does FLATWM_CPU_KERNELS=0)",
    )
    preempt_signal: str = option(
        "SIGUSR1",
        "besides SIGTERM, the signals (comma-separated) on which a TD-MPC2 or offline run checkpoints at once and "
        "exits 75, to be resumed: what a scheduler sends before it kills a job (SLURM: --signal=USR1@60); empty: "
        "SIGTERM only",
    )
    progress: bool = option(True, "show a progress bar")
    enable_wandb: bool = option(False, "also log to Weights & Biases (needs wandb installed)")
    wandb_project: str = option("flatwm", "W&B project")
    wandb_entity: str = option("", "W&B entity (team or user); empty: your default")
    divergence_guard: float = option(
        1e3,  # TD-MPC2's losses stay below ~10; lr=1e4 sends them past 1e3 by the second update
        "stop the run when a loss is not finite or its size exceeds this (the last checkpoint is kept); "
        "0: stop only on non-finite losses",
    )

    # the suites (task prefixes) the agent can train on
    SUITES: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def defaults(cls) -> dict[str, Any]:
        """The config every key of which is at its default, as :func:`to_dict` gives it (what a
        run had for a key its saved config lacks, the key having come into flatwm later)."""
        return to_dict(cls())

    def __post_init__(self) -> None:
        check_ranges(
            self,
            {
                "seed": within(0, 2**32 - 1),
                "steps": at_least(1),
                "eval_freq": at_least(1),
                "eval_episodes": at_least(1),
                "final_eval_episodes": at_least(0),
                "checkpoint_freq": at_least(0),
                "threads": (lambda v: v >= -1, ">= 1, 0 (torch's default) or -1 (follow the free cores)"),
                "divergence_guard": at_least(0),
            },
        )
        parse_signals(self.preempt_signal)
        bad = [k for k in self.keep_checkpoints if not (isinstance(k, int) and not isinstance(k, bool) and k >= 1)]
        if bad:
            raise ConfigError(f"keep_checkpoints must be steps >= 1 (integers), got {bad}")
        if not self.exp_name:
            raise ConfigError("exp_name must not be empty (it names the default run directory)")
        from flatwm.envs.registry import SUITES  # an unknown suite is refused when the task is made, with the nearest

        suite = self.task.partition("/")[0]
        if suite not in self.SUITES and suite in SUITES:
            form = {f.name: f for f in dataclasses.fields(self)}["task"].metadata["help"]
            raise ConfigError(
                f"agent={self.agent} trains on {', '.join(s + '/' for s in self.SUITES)} tasks ({form}), got task={self.task}"
            )
