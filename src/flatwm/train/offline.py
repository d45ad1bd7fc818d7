"""The offline world-model study: TD-MPC2's update on a fixed dataset, measured on held-out episodes.

Online, SAM's effect on the world model is mixed up with its effect on the data (the two arms'
trajectories diverge after the first update). Here the data are fixed: a dataset of whole
episodes (:mod:`flatwm.buffers.datasets`) is split by episode, its last ``heldout_episodes``
held out, and the official TD-MPC2 update (every loss, the policy step and the target EMA
included; SAM at any ``sam.rho`` and ``sam.target``) is applied ``updates`` times to batches
drawn from the rest exactly as the replay draws them. Every ``log_freq`` updates (and before the
first) the run measures, on fixed windows of the train and held-out episodes
(:mod:`flatwm.diagnostics.heldout`): the open-loop latent and reward errors for k = 1..K, the
consistency loss at the training horizon, the value error against discounted returns, and the
generalisation gaps (held-out minus train); at the end (and every ``curvature_freq`` updates),
lambda_max of the consistency loss w.r.t. the dynamics weights and R1 at ``r1_radii`` and the
training radius, on both splits. Writes ``offline.csv`` (a row per measurement), ``final.json``
(the last measurement, the curvature, wall time) and ``checkpoint.pt`` (resumable bit for bit).
Resumed with a larger ``updates``, a finished run goes on to the new budget (see ``check_resume``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flatwm.agents.tdmpc2 import TDMPC2Config, make_agent
from flatwm.agents.tdmpc2_config import BUFFER_SIZE, task_suite
from flatwm.buffers import EpisodeBuffer, datasets
from flatwm.config import ConfigError, at_least, build, check_ranges, option, parse_signals, to_dict
from flatwm.diagnostics.heldout import Windows, fixed_windows, rollout_errors, value_errors
from flatwm.envs import make
from flatwm.train import checkpoint, preempt, threads
from flatwm.train.allocator import keep_freed_memory
from flatwm.train.lock import hold_run_lock
from flatwm.train.logging import CSVLog
from flatwm.train.loop import (
    check_divergence,
    git_revision,
    read_meta,
    write_config,
    write_meta,
    write_run_files,
)
from flatwm.train.run import clear_run_files, plan_start, resolve_device, set_compute
from flatwm.train.seeding import global_rng_state, set_global_rng_state, set_seed

LOG = "offline.csv"
FINAL = "final.json"  # written last: its presence says the run is complete
# the online loop's keys: an offline run counts updates, not environment steps
ONLINE_ONLY = (
    "steps",
    "eval_freq",
    "eval_first",
    "eval_episodes",
    "final_eval_episodes",
    "save_video",
    "seed_steps",
    "buffer_size",
    "checkpoint_freq",
    "keep_checkpoints",
)


@dataclass
class OfflineConfig(TDMPC2Config):
    data_dir: str = option("", "folder of datasets: <data_dir>/<suite>-<task>/<dataset>.pt (flatwm collect)")
    dataset: str = option("random", "the dataset's name in data_dir, or the path of a dataset file (.pt)")
    heldout_episodes: int = option(2, "the dataset's last this many episodes are held out (never trained on)")
    updates: int = option(2000, "updates to make")
    log_freq: int = option(250, "measure both splits every this many updates (and before the first); checkpoint there")
    open_loop: int = option(16, "open-loop horizon K of the latent and reward errors (k = 1..K)")
    metric_windows: int = option(1024, "windows per split the errors are measured on (fixed, spread evenly)")
    value_tail: float = option(
        0.05, "value error on starts whose return was cut where gamma^(T-t) <= this (terminated episodes: all)"
    )
    curvature_windows: int = option(512, "windows per split for lambda_max and R1 (training horizon)")
    curvature_freq: int = option(0, "also measure lambda_max and R1 every this many updates; 0: at the end only")
    lanczos_iter: int = option(40, "Hessian-vector products at most for lambda_max (Lanczos)")
    r1_radii: list[float] = option([1e-3], "radii R1 is measured at on both splits (the training radius too, if > 0)")
    r1_steps: int = option(10, "projected-ascent steps of R1's maximisation")

    def __post_init__(self) -> None:
        defaults = {
            f.name: f.default_factory() if f.default is dataclasses.MISSING else f.default  # type: ignore[misc]
            for f in dataclasses.fields(TDMPC2Config)
            if f.name in ONLINE_ONLY
        }
        # a saved config holds buffer_size resolved from its default -1 to the suite's: that is no change
        resolved = {"buffer_size": BUFFER_SIZE.get(task_suite(self.task, self.suite))}
        changed = [
            f"{k}={getattr(self, k)!r}"
            for k, v in defaults.items()
            if v is not None and getattr(self, k) not in (v, resolved.get(k, v))
        ]
        if changed:
            raise ConfigError(
                f"{', '.join(changed)}: an offline run counts updates (updates=..., log_freq=...); "
                f"{', '.join(ONLINE_ONLY)} apply to online training only"
            )
        super().__post_init__()
        check_ranges(
            self,
            {
                "heldout_episodes": at_least(1),
                "updates": at_least(1),
                "log_freq": at_least(1),
                "open_loop": at_least(1),
                "metric_windows": at_least(1),
                "value_tail": (lambda v: 0 < v < 1, "in (0, 1)"),
                "curvature_windows": at_least(1),
                "curvature_freq": at_least(0),
                "lanczos_iter": at_least(1),
                "r1_steps": at_least(1),
            },
        )
        bad = [r for r in self.r1_radii if not (isinstance(r, (int, float)) and r > 0)]
        if bad:
            raise ConfigError(f"r1_radii must be radii > 0, got {bad}")
        if not self.data_dir and not self.dataset.endswith(".pt"):
            raise ConfigError(
                f"dataset={self.dataset!r} is a name, which needs data_dir=<folder of datasets>; or give a .pt path"
            )

    @classmethod
    def defaults(cls) -> dict[str, Any]:
        # the checks refuse a dataset name without a data_dir: a file stands in (every saved
        # offline config names its own dataset)
        return to_dict(build(cls, {"dataset": "dataset.pt"}))

    def dataset_file(self) -> Path:
        if self.dataset.endswith(".pt"):
            return Path(self.dataset)
        return datasets.dataset_path(Path(self.data_dir), self.task, self.dataset)


def run_dir_of(cfg: OfflineConfig) -> Path:
    if cfg.run_dir:
        return Path(cfg.run_dir)
    name = cfg.dataset_file().stem
    return Path("runs") / "offline" / cfg.task / name / str(cfg.seed) / cfg.exp_name


def split_episodes(data: dict[str, Any], heldout: int, horizon: int) -> tuple[list[Any], list[Any]]:
    episodes = list(data["episodes"])
    if len(episodes) <= heldout:
        raise ValueError(
            f"the dataset has {len(episodes)} episode(s): holding out heldout_episodes={heldout} leaves none to train "
            f"on; collect more or hold out fewer"
        )
    train, held = episodes[:-heldout], episodes[-heldout:]
    for name, eps in (("train", train), ("held-out", held)):
        if max(int(ep["obs"].shape[0]) - 1 for ep in eps) < horizon:
            raise ValueError(f"no {name} episode is as long as the training horizon {horizon}")
    return train, held


class OfflineTrainer:
    def __init__(self, cfg: OfflineConfig, run_dir: Path) -> None:
        self.cfg, self.run_dir = cfg, run_dir
        self.data = datasets.load(cfg.dataset_file(), cfg.task)
        self.train_eps, self.held_eps = split_episodes(self.data, cfg.heldout_episodes, cfg.horizon)
        self.device = resolve_device(cfg.device)
        if self.device.type == "cpu":
            keep_freed_memory()
        set_compute(cfg)
        set_seed(cfg.seed)
        env = make(cfg.task, cfg.seed, cfg.env_import)  # the agent's shapes, episode length and termination head
        try:
            self.agent = make_agent(cfg, env, self.device)
        finally:
            env.close()
        capacity = sum(int(ep["obs"].shape[0]) for ep in self.train_eps)
        self.buffer = EpisodeBuffer(capacity, cfg.horizon, cfg.batch_size)
        for ep in self.train_eps:
            self.buffer.add(ep)
        self.sampler = np.random.default_rng(cfg.seed)
        self.windows = {
            name: fixed_windows(eps, cfg.open_loop, cfg.metric_windows)
            for name, eps in (("train", self.train_eps), ("heldout", self.held_eps))
        }
        self.curvature_windows = {
            name: fixed_windows(eps, cfg.horizon, cfg.curvature_windows)
            for name, eps in (("train", self.train_eps), ("heldout", self.held_eps))
        }
        self.log = CSVLog(run_dir / LOG)
        self.wall = 0.0
        self._losses: list[dict[str, float]] = []

    # ---- measuring ------------------------------------------------------------------------

    def measure(self, curvature: bool) -> dict[str, Any]:
        cfg, agent = self.cfg, self.agent
        agent.model.eval()
        row: dict[str, Any] = {"update": agent.updates}
        for name, eps in (("train", self.train_eps), ("heldout", self.held_eps)):
            errors = rollout_errors(agent, self.windows[name])
            row[f"{name}_consistency"] = errors["consistency"] if "consistency" in errors else math.nan
            for k, (lat, rew) in enumerate(zip(errors["latent"], errors["reward"]), start=1):
                row[f"{name}_latent_{k}"] = lat
                row[f"{name}_reward_{k}"] = rew
            for key, value in value_errors(agent, eps, cfg.value_tail, cfg.metric_windows).items():
                row[f"{name}_{key}"] = value
        for key in ("consistency", "latent_1", f"latent_{cfg.open_loop}", "reward_1", "value_mae"):
            row[f"gap_{key}"] = row[f"heldout_{key}"] - row[f"train_{key}"]
        if curvature:
            row.update(self.curvature())
        return row

    def curvature(self) -> dict[str, float]:
        from flatwm.diagnostics.hessian import hessian_top_eigen
        from flatwm.diagnostics.sharpness import first_order_sharpness, squared_gradient_norm

        cfg, agent = self.cfg, self.agent
        radii = sorted({*map(float, cfg.r1_radii), *([float(cfg.sam.rho)] if cfg.sam.rho > 0 else [])})
        out: dict[str, float] = {}
        for name, w in self.curvature_windows.items():
            loss, params = _consistency_loss(agent, w)
            top = hessian_top_eigen(loss, params, k=1, max_iter=cfg.lanczos_iter)
            out[f"{name}_lambda_max"] = top.values[0]
            out[f"{name}_lanczos_residual"] = top.residuals[0]
            out[f"{name}_lanczos_iter"] = top.iterations
            out[f"{name}_grad_sq"] = squared_gradient_norm(loss, params)
            for rho in radii:
                out[f"{name}_r1_{rho:g}"] = first_order_sharpness(loss, params, rho, steps=cfg.r1_steps)
        return out

    # ---- training -------------------------------------------------------------------------

    def _due(self, update: int, freq: int) -> bool:
        return freq > 0 and update % freq == 0

    def train(self, bar: Any = None) -> dict[str, Any]:
        with preempt.PreemptionGuard(parse_signals(self.cfg.preempt_signal)) as guard:
            return self._train(bar, guard)

    def _train(self, bar: Any, guard: preempt.PreemptionGuard) -> dict[str, Any]:
        cfg, agent = self.cfg, self.agent
        if agent.updates == 0 and not self.log.rows():
            self._write(self.measure(curvature=cfg.curvature_freq > 0))
        while agent.updates < cfg.updates:
            if guard.requested:  # between two updates: a checkpoint here continues exactly
                self._save(complete=False)
                preempt.record(self.run_dir, guard.requested, agent.updates, mid_episode=False)
                raise preempt.Preempted(guard.requested, agent.updates, self.run_dir / checkpoint.CHECKPOINT, "update")
            start = time.perf_counter()
            agent.model.train()
            info = agent.update(self.buffer.sample(self.sampler))
            self.wall += time.perf_counter() - start
            check_divergence(
                info, cfg.divergence_guard, f"update {agent.updates}", self.run_dir / checkpoint.CHECKPOINT
            )
            self._losses.append(info)
            threads.tick()
            if bar is not None:
                bar.update(1)
            n = agent.updates
            if self._due(n, cfg.log_freq) or n == cfg.updates:
                last = n == cfg.updates
                self._write(self.measure(curvature=last or self._due(n, cfg.curvature_freq)))
        final = {
            "task": cfg.task,
            "dataset": str(cfg.dataset_file()),
            "behaviour": self.data["behaviour"],
            "train_episodes": len(self.train_eps),
            "heldout_episodes": len(self.held_eps),
            "train_transitions": self.buffer.transitions,
            "sam": {"rho": cfg.sam.rho, "target": cfg.sam.target, "mode": cfg.sam.mode},
            "seed": cfg.seed,
            "updates": agent.updates,
            "update_seconds": self.wall,
            "last": self.log.rows()[-1],
        }
        (self.run_dir / FINAL).write_text(json.dumps(final, indent=2) + "\n")
        self._save(complete=True)
        return final

    def _write(self, row: dict[str, Any]) -> None:
        if self._losses:
            for key in self._losses[0]:
                values = [d[key] for d in self._losses if isinstance(d.get(key), float)]
                if values:
                    row[f"fit_{key}"] = float(np.mean(values))  # the updates' own losses since the last row
        row["update_seconds"] = self.wall
        self._losses = []
        self.log.write(row)
        self._save(complete=False)

    def _save(self, complete: bool) -> None:
        state = {
            "config": to_dict(self.cfg),
            "agent": self.agent.state_dict(),
            "buffer": None,
            "loop": {
                "complete": complete,
                "update": self.agent.updates,
                "rows": len(self.log.rows()),
                "sampler": self.sampler.bit_generator.state,
                "rng": global_rng_state(),
                "wall": self.wall,
                "losses": self._losses,  # the updates since the last row (a preemption's checkpoint has some)
            },
        }
        checkpoint.save(self.run_dir / checkpoint.CHECKPOINT, state)

    def restore(self) -> int:
        """Continue from the checkpoint; returns the budget (``updates``) it was written under."""
        state = checkpoint.load(self.run_dir / checkpoint.CHECKPOINT)
        loop = state["loop"]
        check_resume(state["config"], self.cfg, int(loop["update"]))
        self.agent.load_state_dict(state["agent"])
        self.sampler.bit_generator.state = loop["sampler"]
        set_global_rng_state(loop["rng"])
        self.wall = float(loop["wall"])
        self._losses = list(loop.get("losses", []))
        self.log.truncate(int(loop["rows"]))
        return int(state["config"]["updates"])


def check_resume(saved: dict[str, Any], cfg: OfflineConfig, done: int) -> None:
    """A resumed run may change how it runs (``checkpoint.FREE_KEYS``) and raise its budget:
    the updates made so far are the ones a run with the larger budget makes first (the
    measurements draw from generators of their own). Nothing else may change."""
    if cfg.updates < done:
        raise ValueError(
            f"updates={cfg.updates} is below the {done} updates the checkpoint has made: a resumed run only goes on"
        )
    checkpoint.refuse_changed_config({**saved, "updates": cfg.updates}, to_dict(cfg), OfflineConfig.defaults())


def record_extension(run_dir: Path, cfg: OfflineConfig, done: int) -> None:
    """The run's budget raised to ``cfg.updates`` after ``done`` updates: its config says the new
    budget, and its meta.json keeps, beside how the run began, how and where it went on."""
    write_config(run_dir, cfg)
    meta = read_meta(run_dir)
    meta.setdefault("extended", []).append(
        {"from_update": done, "updates": cfg.updates, "git_revision": git_revision(), "command": sys.argv}
    )
    write_meta(run_dir, meta)


def _consistency_loss(agent: Any, w: Windows) -> tuple[Any, dict[str, torch.Tensor]]:
    """The training-horizon consistency loss over all of ``w`` (equal weights), as a function of
    the live dynamics weights with the encoder's outputs fixed."""
    parts = []
    for i in range(0, w.count, 512):
        c = w.chunk(i, 512)
        fn, params, _ = agent.dynamics_loss(c.batch())
        parts.append((fn, c.count / w.count))

    def loss() -> torch.Tensor:
        return sum(share * fn() for fn, share in parts)

    return loss, params


def train_offline(cfg: OfflineConfig) -> Path:
    """Run (or, with ``resume=true``, continue) the offline run ``cfg``; returns its directory."""
    run_dir = run_dir_of(cfg)
    plan_start(cfg, run_dir)
    trainer = OfflineTrainer(cfg, run_dir)  # the dataset is read and checked before anything is written
    from tqdm import tqdm

    with hold_run_lock(run_dir):
        start = plan_start(cfg, run_dir)
        if start == "restart":
            clear_run_files(run_dir)
        if start == "resume":
            if trainer.restore() < cfg.updates:
                record_extension(run_dir, cfg, trainer.agent.updates)
        else:
            write_run_files(run_dir, cfg, trainer.device, {"dataset": str(cfg.dataset_file())})
        with tqdm(
            total=cfg.updates,
            initial=trainer.agent.updates,
            desc=f"offline {cfg.task} rho={cfg.sam.rho:g}",
            unit="upd",
            disable=not cfg.progress,
            dynamic_ncols=True,
        ) as bar:
            trainer.train(bar)
    return run_dir
