"""The online loop for agents that learn from windows of the step stream (TWISTER's schedule).

Every step is appended to a :class:`StreamBuffer` as it happens. Until ``prefill`` windows can
be sampled, actions are uniformly random; after that the agent acts (sampling) and updates
``train_ratio`` times per environment step, for ``steps`` steps: as the official schedule, the
run makes ``steps`` updates after the prefill (at ``train_ratio=1``), and its replay is sized so
that no step is ever evicted. ``step`` (in the logs and checkpoints) counts these trained steps,
``env_step`` every environment step, the prefill's too. At an episode boundary: evaluate if due
(every ``eval_freq`` trained steps; greedy episodes on the same environment, with the
human-normalised score when the suite has one), log the finished episode. Checkpoints are taken
every ``checkpoint_freq`` trained steps, mid-episode too
(Atari episodes run up to 27,000 steps), and hold everything needed to continue bit for bit:
agent (with its running attention context), replay, counters, the current observation, every
random generator and the emulator's state.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from flatwm.buffers import StreamBuffer
from flatwm.config import parse_signals
from flatwm.train import checkpoint, preempt, threads
from flatwm.train.logging import RunLogger
from flatwm.train.loop import (
    check_divergence,
    evaluate_and_log,
    keep_due_checkpoints,
    open_logger,
    restore_loop,
    save_loop,
    stop_preempted,
)


@dataclass
class StreamState:
    step: int = 0  # environment steps after the prefill, each followed by train_ratio updates
    env_step: int = 0  # every environment step
    episode: int = 0
    eval_next: bool = False
    next_checkpoint: int = 0
    elapsed: float = 0.0
    episode_return: float = 0.0
    episode_length: int = 0
    acting: bool = False  # whether the agent has taken over from random actions
    done: bool = True  # at an episode boundary
    t0: bool = True  # the next action is an episode's first
    obs: Tensor | None = None
    train_metrics: dict[str, float] = field(default_factory=dict)
    complete: bool = False


class StreamTrainer:
    def __init__(self, cfg: Any, env: Any, agent: Any, run_dir: Path, device: torch.device) -> None:
        self.cfg, self.env, self.agent, self.run_dir, self.device = cfg, env, agent, run_dir, device
        # the prefill ends within prefill + seq_len entries, and each trained step adds at most two
        # (an episode's reset, then the step): nothing is evicted within a run unless buffer_size says
        capacity = max(min(cfg.buffer_size, 2 * cfg.steps + cfg.prefill + cfg.seq_len), cfg.seq_len)
        self.buffer = StreamBuffer(capacity, cfg.seq_len, tuple(env.obs_shape), env.action_dim)
        self.rng = np.random.default_rng(cfg.seed)
        self.state = StreamState(next_checkpoint=cfg.checkpoint_freq)
        self._started = time.perf_counter()

    @functools.cached_property
    def logger(self) -> RunLogger:
        """Opened on first use, so that building a trainer (which checks its config) writes nothing."""
        return open_logger(self.cfg, self.run_dir)

    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / checkpoint.CHECKPOINT

    def _elapsed(self) -> float:
        return self.state.elapsed + time.perf_counter() - self._started

    def save(self, with_buffer: bool = False) -> None:
        save_loop(self, with_buffer)

    def restore(self) -> None:
        self.state = restore_loop(self, StreamState)

    def _common(self) -> dict[str, float]:
        elapsed = self._elapsed()
        s = self.state
        return {
            "step": s.step,
            "env_step": s.env_step,
            "updates": self.agent.updates,
            "episode": s.episode,
            "elapsed_time": elapsed,
            "steps_per_second": s.step / max(elapsed, 1e-9),
        }

    def train(self) -> StreamState:
        cfg, s, env = self.cfg, self.state, self.env
        if s.complete:
            return s
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=s.step, disable=not cfg.progress, unit="step", dynamic_ncols=True)
        self._start_step = s.step  # keep_checkpoints keeps no step this run had passed before it started
        no_action = torch.zeros(env.action_dim)
        guard = preempt.PreemptionGuard(parse_signals(cfg.preempt_signal))
        guard.__enter__()
        try:
            while True:
                if guard.requested:  # between two steps: the checkpoint holds the emulator mid-episode, exactly
                    stop_preempted(self, guard.requested, mid_episode=not s.done)
                periodic = cfg.checkpoint_freq > 0 and 0 < s.next_checkpoint <= s.step
                if periodic:
                    while s.next_checkpoint <= s.step:
                        s.next_checkpoint += cfg.checkpoint_freq
                    self.save()
                keep_due_checkpoints(self, saved=periodic)
                if s.done:
                    if s.eval_next or s.step >= cfg.steps:
                        if stopped := evaluate_and_log(self, bar, lambda: guard.requested):
                            stop_preempted(self, stopped, mid_episode=False)  # the resumed run evaluates
                        s.eval_next = False
                    if s.episode_length > 0:
                        self.logger.log(
                            "train",
                            {
                                **self._common(),
                                "episode_reward": s.episode_return,
                                "episode_length": s.episode_length,
                                "buffer_windows": self.buffer.windows,
                                **s.train_metrics,
                            },
                        )
                        bar.set_postfix(ret=f"{s.episode_return:.1f}", refresh=False)
                        s.episode += 1
                        s.episode_return, s.episode_length = 0.0, 0
                    if s.step >= cfg.steps:
                        break
                    s.obs = env.reset()
                    self.buffer.add(s.obs, no_action, 0.0, 0.0, is_first=True)
                    s.t0, s.done = True, False
                assert s.obs is not None
                if self.buffer.windows >= cfg.prefill:
                    action = self.agent.act(s.obs, t0=s.t0 or not s.acting, eval_mode=False)
                    s.acting = True
                else:
                    action = env.sample_action(self.rng)
                s.obs, reward, s.done, info = env.step(action)
                s.t0 = False
                self.buffer.add(s.obs, action, reward, info["terminated"], is_first=False)
                s.episode_return += reward
                s.episode_length += 1
                s.env_step += 1
                if self.buffer.windows >= cfg.prefill:
                    for _ in range(cfg.train_ratio):
                        s.train_metrics = self.agent.update(self.buffer.sample(self.rng, cfg.batch_size))
                        check_divergence(s.train_metrics, cfg.divergence_guard, f"step {s.step}", self.checkpoint_path)
                        threads.tick()
                    s.step += 1
                    bar.update(1)
                    if s.step % cfg.eval_freq == 0:
                        s.eval_next = True
                if s.step >= cfg.steps:
                    s.done = True  # the run ends mid-episode: log that episode as it stands
            s.complete = True
            self.save()
        finally:
            guard.__exit__()
            bar.close()
            self.logger.close()
        return s
