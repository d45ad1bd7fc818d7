"""The online training loop (TD-MPC2's schedule) for any agent with act / update / value_estimate.

Per step: at an episode boundary, evaluate if due, file the finished episode into the replay
buffer and checkpoint if due; act (random during seeding); step the environment; update (the
whole seed set once at the end of seeding, then once per step). A checkpoint is taken at the
top of an episode boundary and holds everything needed to continue bit for bit: agent, replay,
the finished episode not yet filed, counters, and every random generator (global, the loop's,
the environment's). A resumed run truncates its CSV logs to what they held at the checkpoint.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import platform
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from flatwm import __version__
from flatwm.buffers import EpisodeBuffer
from flatwm.buffers.datasets import entry, stack
from flatwm.config import RunConfig, parse_signals, to_dict
from flatwm.diagnostics.heldout import VALUE_TAIL, complete_starts, discounted_returns, error_summary
from flatwm.envs import Env
from flatwm.envs.base import can_snapshot
from flatwm.nn import cpu_kernels
from flatwm.train import checkpoint, preempt, threads
from flatwm.train.logging import RunLogger
from flatwm.train.seeding import global_rng_state, set_global_rng_state
from flatwm.train.video import write_mp4


class Agent(Protocol):
    updates: int
    discount: float
    episodic: bool

    def act(self, obs: Tensor, t0: bool, eval_mode: bool) -> Tensor: ...

    def update(self, batch: dict[str, Tensor]) -> dict[str, float]: ...

    def value_estimate(self, obs: Tensor) -> float: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


@dataclass
class LoopState:
    step: int = 0
    episode: int = 0
    eval_next: bool = False
    next_checkpoint: int = 0
    elapsed: float = 0.0
    entries: list[dict[str, Tensor]] = field(default_factory=list)  # the episode in progress
    last_info: dict[str, float] = field(default_factory=dict)
    train_metrics: dict[str, float] = field(default_factory=dict)
    complete: bool = False
    mid_episode: bool = False  # checkpointed within an episode (a preemption): the env's snapshot continues it


def seed_steps(cfg: Any, episode_length: int) -> int:
    return cfg.seed_steps if cfg.seed_steps >= 0 else max(1000, 5 * episode_length)


def package_versions() -> dict[str, str]:
    # not flatwm's own: its installed metadata need not be the code that ran (a worktree on PYTHONPATH);
    # meta.json's "flatwm" and "git_revision" name that
    names = ["torch", "numpy", "omegaconf", "dm-control", "mujoco", "gymnasium", "ale-py", "ray"]
    out = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def git_revision() -> str:
    try:
        root = Path(__file__).resolve().parents[3]
        return subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def write_config(run_dir: Path, cfg: RunConfig) -> None:
    (run_dir / "config.json").write_text(json.dumps(to_dict(cfg), indent=2) + "\n")


def read_meta(run_dir: Path) -> dict[str, Any]:
    """The run's meta.json (empty if it has none), to amend and write back with :func:`write_meta`."""
    path = run_dir / "meta.json"
    return json.loads(path.read_text()) if path.exists() else {}


def write_meta(run_dir: Path, meta: dict[str, Any]) -> None:
    """Write meta.json whole or not at all: a kill mid-write leaves the previous one."""
    partial = run_dir / "meta.json.tmp"
    partial.write_text(json.dumps(meta, indent=2, default=str) + "\n")
    partial.replace(run_dir / "meta.json")


def write_run_files(run_dir: Path, cfg: RunConfig, device: torch.device, extra: dict[str, Any]) -> None:
    """The self-description of a run: resolved config, versions, git revision, device."""
    run_dir.mkdir(parents=True, exist_ok=True)
    write_config(run_dir, cfg)
    meta = {
        "flatwm": __version__,
        "packages": package_versions(),
        "git_revision": git_revision(),
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_kernels.cpu_model(),
        "python": platform.python_version(),
        "command": sys.argv,
        **extra,
    }
    write_meta(run_dir, meta)


def evaluate(
    agent: Agent,
    env: Env,
    episodes: int,
    discount: float,
    video: Path | None = None,
    record: list[dict[str, Tensor]] | None = None,
    tick: Callable[[], Any] | None = None,
) -> tuple[dict[str, float], list[dict[str, float]]]:
    """Greedy episodes; also each episode's V-hat(s0) against its discounted return, and, for an agent
    that values states without memory (``value_estimates``), V-hat(s_t) against the discounted return
    from t at every start whose return is complete to within ``VALUE_TAIL`` (the error's mean |e|,
    bias and mean |e - bias| over the episodes' starts together). With ``video``, the first episode is
    rendered and written there as an MP4; with ``record``, each episode is appended to it as the replay
    stores one; ``tick`` is called after each decision."""
    returns, successes, lengths, values = [], [], [], []
    along = hasattr(agent, "value_estimates")
    state_errors: list[np.ndarray] = []
    for i in range(episodes):
        obs, done, ret, mc, scale, t = env.reset(), False, 0.0, 0.0, 1.0, 0
        frames = [env.render()] if video is not None and i == 0 else None  # type: ignore[attr-defined]
        entries = [] if record is None else [entry(obs, torch.full((env.action_dim,), math.nan), math.nan, math.nan)]
        v_hat = agent.value_estimate(obs)
        info: dict[str, float] = {}
        visited, rewards = [obs], []
        while not done:
            action = agent.act(obs, t0=t == 0, eval_mode=True)
            obs, reward, done, info = env.step(action)
            if along:
                visited.append(obs)
                rewards.append(reward)
            if record is not None:
                entries.append(entry(obs, action, reward, info.get("terminated", 0.0)))
            if tick is not None:
                tick()
            if frames is not None:
                frames.append(env.render())  # type: ignore[attr-defined]
            ret += reward
            mc += scale * reward
            scale *= discount
            t += 1
        if frames is not None and video is not None:
            write_mp4(frames, video, env.render_fps)  # type: ignore[attr-defined]
        if record is not None:
            record.append(stack(entries))
        returns.append(ret)
        successes.append(info.get("success", 0.0))
        lengths.append(t)
        row = {"episode": i, "v_hat": v_hat, "v_mc": mc, "abs_error": abs(v_hat - mc)}
        if along:
            n = complete_starts(t, bool(info.get("terminated", 0.0)), discount, VALUE_TAIL)
            g = discounted_returns(np.asarray(rewards, dtype=np.float64), discount)[:n]
            errors = (agent.value_estimates(torch.stack(visited[:n])).numpy() - g) if n else np.zeros(0)  # type: ignore[attr-defined]
            state_errors.append(errors)
            row |= {"states": n, **{f"{k}_states": v for k, v in error_summary(errors).items()}}
        values.append(row)
    summary = {
        "episodes": len(returns),
        "episode_reward": float(np.mean(returns)),
        "episode_reward_std": float(np.std(returns)),
        "episode_success": float(np.mean(successes)),
        "episode_length": float(np.mean(lengths)),
        "value_abs_error": float(np.mean([v["abs_error"] for v in values])),
    }
    if along:
        pooled = np.concatenate(state_errors) if state_errors else np.zeros(0)
        summary |= {f"value_{k}_states": v for k, v in error_summary(pooled).items()}
        summary["value_states"] = len(pooled)
    if hasattr(env, "human_normalised"):  # Atari: the human-normalised score of the mean return
        summary["episode_hns"] = float(env.human_normalised(summary["episode_reward"]))
    return summary, values


class _Interrupted(Exception):
    """A preemption signal arrived during an evaluation."""


def evaluate_and_log(trainer: Any, bar: Any, requested: Callable[[], str | None] = lambda: None) -> str | None:
    """Evaluate a training loop's agent (``Trainer`` or ``StreamTrainer``) now (``final_eval_episodes``
    episodes at the last step where set, else ``eval_episodes``), log the summary to
    ``eval.csv`` and each episode's values to ``value_error.csv``, and write the video if asked.

    ``requested()`` (a preemption guard's signal name, or None) is asked after each decision: an
    evaluation of MPPI episodes can outlast a scheduler's grace by minutes. Where it names a signal,
    the evaluation is abandoned, nothing is logged, the random streams it drew from (global, the
    loop's, the environment's) are put back as they were before it, and the name is returned: the
    caller checkpoints with the evaluation still due, and the resumed run makes it as an
    uninterrupted run would."""
    cfg, step = trainer.cfg, trainer.state.step
    episodes = cfg.final_eval_episodes if cfg.final_eval_episodes and step >= cfg.steps else cfg.eval_episodes
    video = trainer.run_dir / "videos" / f"step_{step}.mp4" if cfg.save_video else None
    from tqdm import tqdm

    before = global_rng_state(), trainer.rng.bit_generator.state, trainer.env.rng_state()

    def tick(ev: Any) -> None:
        ev.update(1)
        if requested():
            raise _Interrupted

    # planning makes evaluation the slowest part of a short run: it gets a bar (decisions) of its own
    total = episodes * trainer.env.max_episode_steps
    started = time.perf_counter()
    try:
        with tqdm(total=total, desc="evaluating", unit="act", disable=bar.disable, leave=False, dynamic_ncols=True) as ev:  # fmt: skip
            summary, values = evaluate(
                trainer.agent, trainer.env, episodes, trainer.agent.discount, video, tick=lambda: tick(ev)
            )
    except _Interrupted:
        set_global_rng_state(before[0])
        trainer.rng.bit_generator.state = before[1]
        trainer.env.set_rng_state(before[2])
        return requested()
    summary["eval_seconds"] = time.perf_counter() - started  # elapsed_time includes it: what training cost is the rest
    bar.unpause()  # the step bar's rate and ETA leave the evaluation's time out
    trainer.logger.log("eval", {**trainer._common(), **summary, "seed": cfg.seed})
    for row in values:
        trainer.logger.log("value_error", {"step": step, **row})
    bar.write(
        f"eval  step {step:>8d}  return {summary['episode_reward']:9.2f}  |V - V-hat| {summary['value_abs_error']:8.2f}"
    )
    return None


def open_logger(cfg: Any, run_dir: Path) -> RunLogger:
    """The run's CSV (and TensorBoard) logs, with W&B when ``cfg.enable_wandb`` (one W&B run per
    run directory and seed, so a resumed run continues the same one)."""
    wandb = None
    if cfg.enable_wandb:
        wandb = {
            "project": cfg.wandb_project,
            "entity": cfg.wandb_entity,
            "name": run_dir.name,
            "config": to_dict(cfg),
            "id": f"{run_dir.name}-{cfg.seed}",
        }
    return RunLogger(run_dir, wandb, resume=cfg.resume)


class DivergedError(ValueError):
    """Training produced a non-finite or exploding loss."""


def check_divergence(metrics: dict[str, float], guard: float, at: str, checkpoint_path: Path) -> None:
    """Stop a training loop whose update returned a non-finite metric or a loss beyond ``guard``
    (its ``divergence_guard``), before it checkpoints the diverged weights; ``at`` says where."""
    for key, value in metrics.items():
        if not isinstance(value, float) or (
            math.isfinite(value) and not (guard > 0 and key.endswith("_loss") and abs(value) > guard)
        ):
            continue
        why = "not finite" if not math.isfinite(value) else f"beyond divergence_guard={guard:g}"
        kept = (
            f"the last checkpoint, {checkpoint_path}, is kept"
            if checkpoint_path.exists()
            else "no checkpoint had been written"
        )
        raise DivergedError(
            f"training diverged at {at}: {key}={value:.4g} ({why}); {kept}. "
            "Lower the learning rate, or set divergence_guard (0: stop only on non-finite values)"
        )


def save_loop(trainer: Any, with_buffer: bool = False) -> None:
    """Checkpoint a training loop (``Trainer`` or ``StreamTrainer``): agent, replay, the loop's
    state, every random generator and the log lengths, so that a resume continues bit for bit.
    The replay is kept where ``save_buffer`` says, or ``with_buffer`` (a preemption: the run must
    resume)."""
    loop = dataclasses.asdict(trainer.state)
    loop["elapsed"] = trainer._elapsed()
    checkpoint.save(
        trainer.checkpoint_path,
        {
            "flatwm": __version__,
            "config": to_dict(trainer.cfg),
            "agent": trainer.agent.state_dict(),
            "buffer": trainer.buffer.state_dict() if trainer.cfg.save_buffer or with_buffer else None,
            "loop": loop,
            "rng": {
                "global": global_rng_state(),
                "loop": trainer.rng.bit_generator.state,
                "env": trainer.env.rng_state(),
            },
            "env_snapshot": trainer.env.snapshot() if loop.get("mid_episode") else None,
            "env_layout": getattr(trainer.env, "layout_version", None),
            "logs": trainer.logger.counts(),
        },
    )


def stop_preempted(trainer: Any, signal_name: str, mid_episode: bool) -> None:
    """A training loop's (``Trainer`` or ``StreamTrainer``) stop on a scheduler's signal: a checkpoint
    with the replay (the run must resume), ``preempted.json``, and :class:`preempt.Preempted`."""
    trainer.save(with_buffer=True)
    preempt.record(trainer.run_dir, signal_name, trainer.state.step, mid_episode)
    raise preempt.Preempted(signal_name, trainer.state.step, trainer.checkpoint_path)


def keep_due_checkpoints(trainer: Any, saved: bool = False) -> None:
    """Keep a copy of the checkpoint for every ``keep_checkpoints`` step reached and not yet kept
    (a resumed run keeps those it had), checkpointing first unless ``saved`` (the checkpoint was
    just written at this step). A step the run had already passed when it started (one added on
    resume) is not kept, since its copy would hold a later step; a warning says so, once."""
    step, run_dir = trainer.state.step, trainer.checkpoint_path.parent
    start = getattr(trainer, "_start_step", 0)
    missing = [
        k
        for k in sorted(set(trainer.cfg.keep_checkpoints))
        if k <= step and not (run_dir / checkpoint.kept_name(k)).exists()
    ]
    passed = [k for k in missing if k < start]
    if passed and not getattr(trainer, "_warned_passed", False):
        trainer._warned_passed = True
        print(
            f"flatwm: warning: keep_checkpoints {passed}: the run had passed them when it resumed (step {start}), "
            "so no copy of them is kept",
            file=sys.stderr,
        )
    due = [k for k in missing if k >= start]
    if not due:
        return
    if not saved:
        trainer.save()
    for k in due:
        checkpoint.copy(trainer.checkpoint_path, run_dir / checkpoint.kept_name(k))


def restore_loop(trainer: Any, state_cls: type) -> Any:
    """Load ``trainer``'s checkpoint into it; returns the loop state (an instance of ``state_cls``)."""
    state = checkpoint.load(trainer.checkpoint_path)
    checkpoint.refuse_changed_config(state["config"], to_dict(trainer.cfg), type(trainer.cfg).defaults())
    checkpoint.check_env_layout(state, trainer.env, trainer.checkpoint_path)
    if state["buffer"] is None and not state["loop"]["complete"]:
        raise ValueError(
            f"{trainer.checkpoint_path} holds no replay buffer (save_buffer=false): it cannot be resumed exactly"
        )
    trainer.agent.load_state_dict(state["agent"])
    if state["buffer"] is not None:
        trainer.buffer.load_state_dict(state["buffer"])
    set_global_rng_state(state["rng"]["global"])
    trainer.rng.bit_generator.state = state["rng"]["loop"]
    if state["loop"].get("mid_episode"):
        trainer.env.reset()  # a started episode for the snapshot to continue (its draws are then undone)
        trainer.env.restore(state["env_snapshot"])
    else:
        trainer.env.set_rng_state(state["rng"]["env"])
    trainer.logger.truncate(state["logs"])
    return state_cls(**state["loop"])


def check_final_evaluation(cfg: Any, episode_length: int, episodic: bool) -> None:
    """``final_eval_episodes`` needs an evaluation on the last step. The loop evaluates at the first
    episode boundary at or after each multiple of ``eval_freq`` and stops after step ``steps``, so
    with episodes of ``episode_length`` steps one falls there only if ``steps`` ends an episode
    and a multiple of ``eval_freq`` lies within that last episode."""
    if not cfg.final_eval_episodes:
        return
    last_multiple = cfg.steps - cfg.steps % cfg.eval_freq
    if cfg.steps % episode_length or last_multiple <= cfg.steps - episode_length:
        raise ValueError(
            f"final_eval_episodes={cfg.final_eval_episodes}: no evaluation falls on the last step (steps={cfg.steps}, "
            f"eval_freq={cfg.eval_freq}, episodes of {episode_length} steps; the loop evaluates at the first episode "
            "boundary at or after each multiple of eval_freq): make steps end an episode with a multiple of eval_freq "
            "in that episode, or final_eval_episodes=0"
        )
    if episodic:
        warnings.warn(
            f"final_eval_episodes={cfg.final_eval_episodes}: {cfg.task}'s episodes can end early, so the last "
            "evaluation may fall before the last step and take eval_episodes episodes",
            stacklevel=2,
        )


class Trainer:
    def __init__(self, cfg: Any, env: Env, agent: Agent, run_dir: Path, device: torch.device) -> None:
        self.cfg, self.env, self.agent, self.run_dir, self.device = cfg, env, agent, run_dir, device
        self.episode_length = env.max_episode_steps
        self.seed_steps = seed_steps(cfg, self.episode_length)
        if self.seed_steps < self.episode_length:
            raise ValueError(
                f"seed_steps={self.seed_steps} is shorter than one episode of {cfg.task} ({self.episode_length} steps): "
                "the replay buffer would be empty when learning starts; use seed_steps >= the episode length or -1"
            )
        check_final_evaluation(cfg, self.episode_length, agent.episodic)
        # capacity min(buffer_size, steps) as official, but never less than one whole episode
        capacity = max(min(cfg.buffer_size, cfg.steps), self.episode_length + 1)
        self.buffer = EpisodeBuffer(capacity, cfg.horizon, cfg.batch_size)
        self.rng = np.random.default_rng(cfg.seed)
        self.state = LoopState(next_checkpoint=cfg.checkpoint_freq)
        self._started = time.perf_counter()

    # ---- checkpoints ----------------------------------------------------------------------

    @functools.cached_property
    def logger(self) -> RunLogger:
        """Opened on first use, so that building a trainer (which checks its config) writes nothing."""
        return open_logger(self.cfg, self.run_dir)

    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / checkpoint.CHECKPOINT

    def save(self, with_buffer: bool = False) -> None:
        save_loop(self, with_buffer)

    def restore(self) -> None:
        self.state = restore_loop(self, LoopState)

    def _elapsed(self) -> float:
        return self.state.elapsed + time.perf_counter() - self._started

    # ---- the loop -------------------------------------------------------------------------

    def _common(self) -> dict[str, float]:
        elapsed = self._elapsed()
        return {
            "step": self.state.step,
            "episode": self.state.episode,
            "elapsed_time": elapsed,
            "steps_per_second": self.state.step / max(elapsed, 1e-9),
        }

    def _random_action(self) -> Tensor:
        return torch.from_numpy(self.rng.uniform(-1.0, 1.0, self.env.action_dim).astype(np.float32))

    def _step_bar(self, initial: int) -> Any:
        from tqdm import tqdm

        desc = "seeding" if initial < self.seed_steps else "training"
        return tqdm(
            total=self.cfg.steps,
            initial=initial,
            desc=desc,
            disable=not self.cfg.progress,
            unit="step",
            dynamic_ncols=True,
        )

    def _pretrain(self, bar: Any) -> Any:
        """The burst of ``seed_steps`` updates when learning starts, with a bar of its own (updates
        done / to do). The step bar is then started afresh: its rate and ETA measured on the fast
        random steps, or across the burst, would say nothing about the planned steps to come."""
        from tqdm import tqdm

        with tqdm(
            total=self.seed_steps,
            desc="pretraining",
            unit="update",
            disable=bar.disable,
            leave=False,
            dynamic_ncols=True,
        ) as burst:
            for _ in range(self.seed_steps):
                self.state.train_metrics = self.agent.update(self.buffer.sample(self.rng))
                check_divergence(
                    self.state.train_metrics, self.cfg.divergence_guard, f"step {self.state.step}", self.checkpoint_path
                )
                burst.update(1)
                threads.tick()
        bar.close()
        return self._step_bar(min(self.state.step, self.cfg.steps))

    def _preempt(self, signal_name: str, mid_episode: bool) -> None:
        """Checkpoint here (mid-episode too, with the environment's snapshot), say so, and stop."""
        self.state.mid_episode = mid_episode
        stop_preempted(self, signal_name, mid_episode)

    def train(self) -> LoopState:
        cfg, s, env = self.cfg, self.state, self.env
        if s.complete:
            return s
        bar = self._step_bar(min(s.step, cfg.steps))
        self._start_step = s.step  # keep_checkpoints keeps no step this run had passed before it started
        obs: Tensor | None = s.entries[-1]["obs"] if s.mid_episode else None
        done = not s.mid_episode
        s.mid_episode = False
        snapshots = can_snapshot(env)
        guard = preempt.PreemptionGuard(parse_signals(cfg.preempt_signal))
        guard.__enter__()
        try:
            while s.step <= cfg.steps:
                if guard.requested and (done or snapshots):
                    self._preempt(guard.requested, mid_episode=not done)
                periodic = done and cfg.checkpoint_freq > 0 and 0 < s.next_checkpoint <= s.step
                if periodic:
                    while s.next_checkpoint <= s.step:
                        s.next_checkpoint += cfg.checkpoint_freq
                    self.save()
                if done:
                    keep_due_checkpoints(self, saved=periodic)
                if s.step % cfg.eval_freq == 0 and (s.step > 0 or cfg.eval_first):
                    s.eval_next = True
                if done:
                    if s.eval_next:
                        if stopped := evaluate_and_log(self, bar, lambda: guard.requested):
                            self._preempt(stopped, mid_episode=False)  # eval_next kept: the resumed run evaluates
                        s.eval_next = False
                    if s.step > 0:
                        if s.last_info.get("terminated", 0.0) and not self.agent.episodic:
                            raise ValueError(
                                "the environment terminated an episode but the agent has no termination head; set episodic=true"
                            )
                        episode = stack(s.entries)
                        self.logger.log(
                            "train",
                            {
                                **self._common(),
                                "episode_reward": float(episode["reward"][1:].sum()),
                                "episode_length": len(s.entries) - 1,
                                "episode_success": s.last_info.get("success", 0.0),
                                **s.train_metrics,
                            },
                        )
                        self.buffer.add(episode)
                        s.episode += 1
                    obs = env.reset()
                    s.entries = [entry(obs, torch.full((env.action_dim,), math.nan), math.nan, math.nan)]
                else:
                    assert obs is not None
                if s.step > self.seed_steps:
                    action = self.agent.act(obs, t0=len(s.entries) == 1, eval_mode=False)
                else:
                    action = self._random_action()
                obs, reward, done, s.last_info = env.step(action)
                s.entries.append(entry(obs, action, reward, s.last_info.get("terminated", 0.0)))
                if s.step == self.seed_steps:
                    bar = self._pretrain(bar)
                elif s.step > self.seed_steps:
                    s.train_metrics = self.agent.update(self.buffer.sample(self.rng))
                    check_divergence(s.train_metrics, self.cfg.divergence_guard, f"step {s.step}", self.checkpoint_path)
                threads.tick()
                s.step += 1
                if s.step <= cfg.steps:
                    bar.update(1)
                    if done:
                        last_return = float(sum(float(e["reward"]) for e in s.entries[1:]))
                        bar.set_postfix(ret=f"{last_return:.1f}", refresh=False)
            s.complete = True
            self.save()
        finally:
            guard.__exit__()
            bar.close()
            self.logger.close()
        return s
