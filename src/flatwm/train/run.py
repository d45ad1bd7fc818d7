"""From a resolved config to a finished run directory."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import ModuleType
from typing import Any

import torch

from flatwm.agents import agent_module
from flatwm.config import to_dict
from flatwm.envs import make
from flatwm.nn import cpu_kernels
from flatwm.train import checkpoint
from flatwm.train.allocator import keep_freed_memory
from flatwm.train.lock import hold_run_lock
from flatwm.train.logging import kept_logs
from flatwm.train.loop import Trainer, read_meta, write_meta, write_run_files
from flatwm.train.seeding import set_seed
from flatwm.train.stream import StreamTrainer
from flatwm.train.video import check_can_record
from flatwm.world_models.tdmpc2_official import load_official_file


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {name!r}") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} but CUDA is not available here; use device=cpu or device=auto")
    return device


def set_compute(cfg: Any) -> None:
    """The run's intra-op threads and, where ``cpu_kernels=false``, the fused CPU kernels off."""
    set_threads(cfg.threads)
    if not cfg.cpu_kernels:
        cpu_kernels.set_enabled(False)


def set_threads(threads: int) -> None:
    """``threads`` > 0: that many; 0: torch's default; -1: follow the free cores (flatwm.train.threads)."""
    if threads > 0:
        torch.set_num_threads(threads)
    elif threads == -1:
        from flatwm.train.threads import follow_free_cores

        follow_free_cores()


def setup(cfg: Any) -> tuple[Any, Any, torch.device]:
    """Device, threads and seeds from ``cfg``, then its environment and a fresh agent."""
    device = resolve_device(cfg.device)
    if device.type == "cpu":
        keep_freed_memory()
    set_compute(cfg)
    set_seed(cfg.seed)
    env = make(cfg.task, cfg.seed, cfg.env_import)
    return env, agent_module(cfg.agent).make_agent(cfg, env, device), device


# an agent module's LOOP -> the trainer that runs it
LOOPS: dict[str, type] = {"episodes": Trainer, "stream": StreamTrainer}


def trainer_for(module: ModuleType) -> type:
    loop = getattr(module, "LOOP", None)
    if loop not in LOOPS:
        raise ValueError(f"agent module {module.__name__} declares LOOP={loop!r}; loops: {', '.join(LOOPS)}")
    return LOOPS[loop]


def default_run_dir(cfg: Any) -> Path:
    return Path("runs") / cfg.agent / cfg.task / str(cfg.seed) / cfg.exp_name


def run_dir_of(cfg: Any) -> Path:
    return Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)


# what a run writes in its directory besides the checkpoint: cleared when a run that died before
# its first checkpoint starts again (never anything else: the directory may hold the user's files)
RUN_FILES = (
    "config.json",
    "meta.json",
    "eval.csv",
    "train.csv",
    "value_error.csv",
    "offline.csv",
    "final.json",
    "meta.json.tmp",
    checkpoint.CHECKPOINT + ".tmp",
)
# the logs whose presence says a run got as far as measuring something
FIRST_LOGS = ("eval.csv", "offline.csv")
RUN_DIRS = ("tensorboard", "videos")


def plan_start(cfg: Any, run_dir: Path) -> str:
    """How ``train`` starts in ``run_dir``: ``fresh``, ``resume`` (from its checkpoint) or ``restart``
    (a run with the same config died before its first checkpoint: start it again from step 0)."""
    if run_dir.exists() and not run_dir.is_dir():
        raise FileExistsError(f"run_dir={run_dir} is a file; expected a directory (a new one, or a run's)")
    has_checkpoint = (run_dir / checkpoint.CHECKPOINT).exists()
    if has_checkpoint:
        if not cfg.resume:
            raise FileExistsError(
                f"{run_dir} already holds a run; pass resume=true to continue it, or choose another run_dir or exp_name"
            )
        return "resume"
    saved = run_dir / "config.json"
    kept, why = kept_logs(run_dir)
    if kept:  # logs that no checkpoint backs: a start would clear them, a resume has nothing to load
        raise FileExistsError(f"{why}; choose another run_dir or exp_name")
    if not saved.exists():
        if cfg.resume:
            raise FileNotFoundError(
                f"resume=true but {run_dir} holds no run (no {checkpoint.CHECKPOINT}, no config.json)"
            )
        return "fresh"
    if not cfg.resume:
        if any((run_dir / name).exists() for name in FIRST_LOGS):
            raise FileExistsError(
                f"{run_dir} holds a run that stopped before its first checkpoint; pass resume=true to start it "
                "again from step 0, or choose another run_dir or exp_name"
            )
        return "restart"  # it died before logging anything: its files go, as with resume=true
    try:
        saved_config = json.loads(saved.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read {saved}: {err}") from None
    checkpoint.refuse_changed_config(saved_config, to_dict(cfg), type(cfg).defaults())
    return "restart"


def clear_run_files(run_dir: Path) -> None:
    """Remove what a run writes besides its checkpoint (``RUN_FILES``, ``RUN_DIRS``) and nothing else."""
    for name in RUN_FILES:
        (run_dir / name).unlink(missing_ok=True)
    for name in RUN_DIRS:
        if (run_dir / name).is_dir():
            shutil.rmtree(run_dir / name)


def train(cfg: Any) -> Path:
    """Train (or, with ``resume=true``, continue) the run described by ``cfg``; returns its directory.
    Everything that can be checked is checked before the directory is touched; the run then holds
    the directory's lock (see :mod:`flatwm.train.lock`) until it ends."""
    run_dir = run_dir_of(cfg)
    first = plan_start(cfg, run_dir)  # refuse early, before the environment is built
    env, agent, device = setup(cfg)
    try:
        if cfg.save_video:
            check_can_record(env)
        if getattr(cfg, "init", "") and first != "resume":  # a resumed run has its own weights
            load_official_file(agent.model, Path(cfg.init))
        module = agent_module(cfg.agent)
        trainer = trainer_for(module)(cfg, env, agent, run_dir, device)  # checks the config against the task
        with hold_run_lock(run_dir):
            start = plan_start(cfg, run_dir)  # again: another process may have written it meanwhile
            if start == "restart":
                print(f"{run_dir}: the run stopped before its first checkpoint; starting it again from step 0")
                clear_run_files(run_dir)
            if start == "resume":
                trainer.restore()
            else:
                # "complete" says, once the checkpoint is gone, whether the logs are a whole run
                write_run_files(
                    run_dir, cfg, device, {"description": module.describe(cfg, env, agent), "complete": False}
                )
            trainer.train()
            write_meta(run_dir, read_meta(run_dir) | {"complete": True})
    finally:
        env.close()
    return run_dir
