"""From a resolved config to a finished run directory."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType
from typing import Any

import torch

from flatwm.agents import agent_module
from flatwm.envs import make
from flatwm.train import checkpoint
from flatwm.train.allocator import keep_freed_memory
from flatwm.train.loop import Trainer, write_run_files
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


def setup(cfg: Any) -> tuple[Any, Any, torch.device]:
    """Device, threads and seeds from ``cfg``, then its environment and a fresh agent."""
    device = resolve_device(cfg.device)
    if device.type == "cpu":
        keep_freed_memory()
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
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


def train(cfg: Any) -> Path:
    """Train (or, with ``resume=true``, continue) the run described by ``cfg``; returns its directory."""
    run_dir = run_dir_of(cfg)
    has_run = (run_dir / checkpoint.CHECKPOINT).exists() or (run_dir / "eval.csv").exists()
    if has_run and not cfg.resume:
        raise FileExistsError(
            f"{run_dir} already holds a run; pass resume=true to continue it, or choose another run_dir or exp_name"
        )
    if cfg.resume and not (run_dir / checkpoint.CHECKPOINT).exists():
        raise FileNotFoundError(f"resume=true but {run_dir / checkpoint.CHECKPOINT} does not exist")
    env, agent, device = setup(cfg)
    try:
        if cfg.save_video:
            check_can_record(env)  # before anything is written
        if getattr(cfg, "init", "") and not cfg.resume:  # a resumed run has its own weights
            load_official_file(agent.model, Path(cfg.init))
        module = agent_module(cfg.agent)
        if not cfg.resume:
            write_run_files(run_dir, cfg, device, {"description": module.describe(cfg, env, agent)})
        trainer = trainer_for(module)(cfg, env, agent, run_dir, device)
        if cfg.resume:
            trainer.restore()
        trainer.train()
    finally:
        env.close()
    return run_dir
