"""Shared settings for the integration tests: a TD-MPC2 small enough to train in seconds."""

from __future__ import annotations

import os

# MuJoCo picks its GL backend when it is first imported: software EGL, as flatwm's suites use
os.environ.setdefault("MUJOCO_GL", "egl")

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
