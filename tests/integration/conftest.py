"""Shared settings for the integration tests (their tiny TD-MPC2 config is in tiny.py)."""

from __future__ import annotations

import os

# MuJoCo picks its GL backend when it is first imported: software EGL, as flatwm's suites use
os.environ.setdefault("MUJOCO_GL", "egl")
