"""The commands of one run: train, eval, collect, offline, describe, render, bench."""

from __future__ import annotations

import dataclasses
import inspect
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from flatwm.cli.common import _agent_help, _config, with_official_keys
from flatwm.config import ConfigError, RunConfig, at_least, build, check_value, help_lines, parse_overrides


def cmd_train(overrides: Sequence[str]) -> int:
    from flatwm.train import checkpoint
    from flatwm.train.preempt import PREEMPTED_EXIT, Preempted
    from flatwm.train.run import run_dir_of, train

    cfg = _config(overrides)
    try:
        run_dir = train(cfg)
    except Preempted as stop:
        print(f"flatwm train: {stop}", file=sys.stderr)
        return PREEMPTED_EXIT
    except KeyboardInterrupt:
        run_dir = run_dir_of(cfg)
        if (run_dir / checkpoint.CHECKPOINT).exists():
            left = f"its last checkpoint, {run_dir / checkpoint.CHECKPOINT}, is kept: continue it with resume=true"
        elif (run_dir / "config.json").exists():
            left = "it had no checkpoint yet: resume=true starts it again from step 0"
        else:
            left = "nothing was written"
        print(f"flatwm train: interrupted; {left}", file=sys.stderr)
        return 130
    print(f"run finished: {run_dir}")
    return 0


def cmd_eval(overrides: Sequence[str]) -> int:
    from flatwm.agents import agent_module
    from flatwm.config import from_dict
    from flatwm.train import checkpoint
    from flatwm.train.loop import evaluate
    from flatwm.train.run import setup
    from flatwm.train.video import check_can_record
    from flatwm.world_models.tdmpc2_official import is_official, load_official

    values = parse_overrides(overrides)
    if "checkpoint" not in values:
        raise ConfigError(
            "flatwm eval needs checkpoint=PATH (a run's checkpoint.pt or its directory, or an official TD-MPC2 .pt)"
        )
    path = Path(str(values.pop("checkpoint")))
    path = path / checkpoint.CHECKPOINT if path.is_dir() else path
    state = checkpoint.read(path)
    video = Path(str(values.pop("video"))) if "video" in values else None
    official = is_official(state)
    if not official:
        checkpoint.check(state, path)
    if official:  # the weights alone: the task and the model's keys come from the command line
        if "task" not in values:
            raise ConfigError("an official TD-MPC2 checkpoint does not record its task: pass task=dmc/<domain>-<task>")
        if values.get("agent", "tdmpc2") != "tdmpc2":
            raise ConfigError(f"{path} is an official TD-MPC2 checkpoint, not one for agent={values['agent']}")
        cfg = build(agent_module("tdmpc2").Config, with_official_keys(values, state, "eval"))
        step = None
    else:
        saved = dict(state["config"])
        bad = set(values) - set(EVAL_KEYS)
        if bad:
            raise ConfigError(
                f"flatwm eval accepts {sorted({*EVAL_KEYS, 'video'})} besides checkpoint=, got {sorted(bad)}"
            )
        saved.update(values)
        cfg = from_dict(agent_module(saved["agent"]).Config, saved)
        step = state["loop"]["step"]
    env, agent, _ = setup(cfg)
    try:
        if video is not None:
            check_can_record(env)
        if official:
            load_official(agent.model, state, str(path))
        else:
            checkpoint.check_env_layout(state, env, path)
            agent.load_state_dict(state["agent"])
        summary, values_rows = evaluate(agent, env, cfg.eval_episodes, agent.discount, video)
    finally:
        env.close()
    print(json.dumps({"checkpoint": str(path), "step": step, **summary, "value_error": values_rows}, indent=2))
    return 0


def cmd_describe(overrides: Sequence[str]) -> int:
    from flatwm.agents import agent_module
    from flatwm.envs import make

    cfg = _config(overrides, "describe")
    env = make(cfg.task, cfg.seed, cfg.env_import)
    try:
        described = agent_module(cfg.agent).describe(cfg, env)
        if hasattr(env, "describe"):  # the environment's own account: dims, actuators, reward terms
            described["environment"] = env.describe()
        print(json.dumps(described, indent=2))
    finally:
        env.close()
    return 0


BENCH_KEYS = {
    "tdmpc2": {
        "task",
        "model_size",
        "batch_size",
        "repeats",
        "warmup",
        "threads",
        "device",
        "rho",
        "compile",
        "profile",
    },
    "twister": {"task", "presets", "repeats", "warmup", "threads", "device", "rho"},
}

BENCH_MINIMA = {"repeats": 1, "warmup": 0, "threads": 1, "batch_size": 1, "model_size": 1, "rho": 0}

# what flatwm eval may change of a run's saved config (the checkpoint's own values are the defaults)
EVAL_KEYS = ("eval_episodes", "seed", "device", "threads")

# flatwm render's keys: (default, help); None: required
RENDER_KEYS: dict[str, tuple[object, str]] = {
    "task": (None, "the task to draw, e.g. humanoidbench/h1hand-walk"),
    "out": ("frame.png", "the image written"),
    "seed": (0, "seed of the environment and of the random actions"),
    "steps": (0, "random actions taken before the frame is drawn"),
    "width": (640, "image width in pixels"),
    "height": (480, "image height in pixels"),
}


def keys_help(command: str, overrides: Sequence[str]) -> str:
    """What ``flatwm COMMAND --help`` lists: each key the command takes, with its default."""
    if command in ("train", "describe"):
        return _agent_help(overrides)
    if command in ("collect", "offline"):
        from flatwm.train.collect import CollectConfig
        from flatwm.train.offline import ONLINE_ONLY, OfflineConfig

        lines = help_lines(CollectConfig) if command == "collect" else help_lines(OfflineConfig, skip=ONLINE_ONLY)
        return "keys (key=value):\n" + "\n".join(lines)
    if command == "eval":
        helps = {f.name: f.metadata["help"] for f in dataclasses.fields(RunConfig)}  # the keys' own help
        return "keys (key=value):\n" + "\n".join(
            [
                "  checkpoint (required): a run's checkpoint.pt or its directory, or an official TD-MPC2 .pt",
                "  video (default: none): write the first episode to this .mp4",
                *(f"  {k} (default: the run's own): {helps[k]}" for k in EVAL_KEYS),
                "  task (required), model_size, ... (default: what its tensors fix): an official TD-MPC2 .pt,"
                " which records no config, takes train's keys",
            ]
        )
    if command == "render":
        return "keys (key=value):\n" + "\n".join(
            f"  {k} ({'required' if d is None else f'default {d!r}'}): {text}" for k, (d, text) in RENDER_KEYS.items()
        )
    if command != "bench":
        raise ValueError(f"no key list for command {command!r}")
    from flatwm import bench

    lines = []
    for what in BENCH_KEYS:
        params = inspect.signature(getattr(bench, f"bench_{what}")).parameters
        lines.append(f"flatwm bench {what} keys (key=value), and out=PATH (the JSON written; default: printed):")
        for k in (k for k in params if k in BENCH_KEYS[what]):
            default = params[k].default
            shown = ",".join(default) if isinstance(default, tuple) else repr(default)  # as typed: presets=tiny,paper
            lines.append(f"  {k} (default {shown})")
    return "\n".join(lines)


def cmd_render(overrides: Sequence[str]) -> int:
    import numpy as np

    from flatwm.envs import make

    given = parse_overrides(overrides)
    bad = sorted(set(given) - set(RENDER_KEYS))
    if bad or "task" not in given:
        said = f"got {bad}" if bad else "task= is missing"
        raise ConfigError(f"flatwm render takes task=... and {sorted(set(RENDER_KEYS) - {'task'})}: {said}")
    values = {**{k: default for k, (default, _) in RENDER_KEYS.items() if default is not None}, **given}
    for key in ("seed", "steps", "width", "height"):  # checked before the scene is built
        check_value(key, values[key], at_least(1 if key in ("width", "height") else 0), integer=True)
    env = make(str(values["task"]), values["seed"])
    if not hasattr(env, "render"):
        env.close()
        raise ConfigError(f"{env.name} has no renderer; flatwm render draws the dmc/, atari/ and humanoidbench/ tasks")
    try:
        env.reset()
        rng = np.random.default_rng(values["seed"])
        for _ in range(values["steps"]):  # random actions first, to show a moving robot
            env.step(rng.uniform(-1, 1, env.action_dim))
        frame = env.render(values["width"], values["height"])
    finally:
        env.close()
    import matplotlib.pyplot as plt

    out = Path(str(values["out"]))
    out.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(out, frame)
    print(f"wrote {out} ({frame.shape[1]}x{frame.shape[0]})")
    return 0


def cmd_bench(overrides: Sequence[str]) -> int:
    from flatwm import bench

    args = list(overrides)
    what = args.pop(0) if args and "=" not in args[0] else "tdmpc2"
    if what not in BENCH_KEYS:
        raise ConfigError(f"flatwm bench knows {sorted(BENCH_KEYS)}, got {what!r}")
    values = parse_overrides(args)
    out = values.pop("out", None)
    bad = set(values) - BENCH_KEYS[what]
    if bad:
        raise ConfigError(f"flatwm bench {what} takes {sorted(BENCH_KEYS[what])} and out=PATH, got {sorted(bad)}")
    if "presets" in values:
        values["presets"] = tuple(str(values["presets"]).split(","))
    defaults = inspect.signature(getattr(bench, f"bench_{what}")).parameters
    for key, value in values.items():
        kind = type(defaults[key].default)  # each bench argument has the type of its default
        if isinstance(value, bool) != (kind is bool) or not isinstance(value, (int, float) if kind is float else kind):
            raise ConfigError(f"bench {what}: {key} must be of type {kind.__name__}, got {value!r}")
        if key in BENCH_MINIMA:
            check_value(key, value, at_least(BENCH_MINIMA[key]))
    result = getattr(bench, f"bench_{what}")(**values)
    text = json.dumps(result, indent=2)
    if out:
        Path(str(out)).parent.mkdir(parents=True, exist_ok=True)
        Path(str(out)).write_text(text + "\n")
    print(text)
    return 0


def cmd_collect(overrides: Sequence[str]) -> int:
    from tqdm import tqdm

    from flatwm.envs import make
    from flatwm.train.collect import CollectConfig, collect, partial_path
    from flatwm.train.preempt import PREEMPTED_EXIT, Preempted

    cfg = build(CollectConfig, parse_overrides(overrides))
    if cfg.source and not Path(cfg.source).exists():  # before the progress bar draws
        raise ConfigError(f"source={cfg.source}: no such TD-MPC2 checkpoint or run directory")
    path = cfg.path()  # collect() refuses an existing dataset before any episode is played
    env = make(cfg.task, cfg.seed, cfg.env_import)  # refuse an unknown task before anything runs
    total = cfg.episodes * env.max_episode_steps
    env.close()
    partial = partial_path(path)
    if partial.exists() and cfg.behaviour != "replay":
        print(f"flatwm collect: going on from the whole episodes in {partial}")
    try:
        with tqdm(total=total, desc=f"collect {cfg.task}", unit="step", disable=not cfg.progress) as bar:
            data = collect(
                cfg.task,
                path,
                cfg.episodes,
                cfg.seed,
                cfg.behaviour,
                cfg.source,
                cfg.random_prob,
                cfg.env_import,
                bar.update,
            )
    except KeyboardInterrupt:
        kept = f"whole episodes are kept in {partial}; " if partial.exists() else ""
        print(f"flatwm collect: interrupted; {kept}the same command goes on from there", file=sys.stderr)
        return 130
    except Preempted as stop:
        kept = f"{stop.step} whole episode(s) are kept in {partial}; " if partial.exists() else ""
        print(
            f"flatwm collect: stopped by {stop.signal_name}; {kept}the same command goes on from there", file=sys.stderr
        )
        return PREEMPTED_EXIT
    steps = sum(int(ep["obs"].shape[0]) - 1 for ep in data["episodes"])
    print(f"wrote {path}: {len(data['episodes'])} episodes, {steps} transitions ({data['behaviour']})")
    return 0


def cmd_offline(overrides: Sequence[str]) -> int:
    from flatwm.train.offline import FINAL, OfflineConfig, run_dir_of, train_offline
    from flatwm.train.preempt import PREEMPTED_EXIT, Preempted

    cfg = build(OfflineConfig, parse_overrides(overrides))
    try:
        run_dir = train_offline(cfg)
    except Preempted as stop:
        print(f"flatwm offline: {stop}", file=sys.stderr)
        return PREEMPTED_EXIT
    except KeyboardInterrupt:
        print(f"flatwm offline: interrupted; continue it with resume=true ({run_dir_of(cfg)})", file=sys.stderr)
        return 130
    last = json.loads((run_dir / FINAL).read_text())["last"]
    k = cfg.open_loop
    print(
        f"run finished: {run_dir}\n  held-out: consistency {float(last['heldout_consistency']):.4g}, "
        f"latent error k=1 {float(last['heldout_latent_1']):.4g} / k={k} {float(last[f'heldout_latent_{k}']):.4g}, "
        f"lambda_max {float(last['heldout_lambda_max']):.4g}"
    )
    return 0


COMMANDS = {
    "train": (cmd_train, "train an agent: flatwm train agent=tdmpc2 task=dmc/dog-run [key=value ...]"),
    "eval": (
        cmd_eval,
        "evaluate a checkpoint: flatwm eval checkpoint=PATH [eval_episodes=N seed=S video=OUT.mp4]; "
        "an official TD-MPC2 .pt also takes task=... [model_size=N]",
    ),
    "collect": (
        cmd_collect,
        "collect a fixed dataset: flatwm collect task=dmc/dog-run behaviour=random episodes=12 data_dir=DIR "
        "[behaviour=planner source=CHECKPOINT random_prob=P]",
    ),
    "offline": (
        cmd_offline,
        "train TD-MPC2 on a fixed dataset, measured on held-out episodes: flatwm offline task=... data_dir=DIR "
        "dataset=random sam.rho=1e-3 updates=2000",
    ),
    "describe": (cmd_describe, "print shapes and parameter counts: flatwm describe agent=tdmpc2 task=dmc/dog-run"),
    "render": (
        cmd_render,
        "draw a task's scene: flatwm render task=humanoidbench/h1hand-walk out=frame.png [steps=N seed=S]",
    ),
    "bench": (
        cmd_bench,
        "time updates (SAM off/on) and act(): flatwm bench tdmpc2 [task=dmc/dog-run repeats=20 out=PATH] | "
        "flatwm bench twister [presets=tiny,paper repeats=5 out=PATH]",
    ),
}
