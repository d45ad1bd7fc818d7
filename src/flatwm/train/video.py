"""Evaluation videos: frames from an environment's ``render()`` written as MP4 with OpenCV."""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Any

import numpy as np


def check_can_record(env: Any) -> None:
    """Refuse ``save_video=true`` before training starts where no video could be written."""
    if not hasattr(env, "render"):
        raise ValueError(
            f"save_video=true but {env.name} has no renderer; videos are made for the dmc/, atari/ and "
            "humanoidbench/ tasks (set save_video=false)"
        )
    try:
        import cv2  # noqa: F401
    except ImportError as err:
        raise ImportError(
            "save_video=true needs OpenCV to write MP4s: pip install opencv-python-headless "
            "(it comes with flatwm's dmc, atari and humanoid extras)"
        ) from err


def write_mp4(frames: list[np.ndarray], path: Path, fps: float) -> Path:
    """Write RGB frames (all of one size) to ``path`` (MPEG-4 Part 2, which OpenCV's wheels encode)."""
    import cv2

    if not frames:
        raise ValueError(f"no frames to write to {path}")
    height, width = frames[0].shape[:2]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.mp4")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV could not open a video writer for {tmp}")
    try:
        for frame in frames:
            writer.write(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    # OpenCV reports no write error (a full disk leaves a file without its index): read the count back
    reader = cv2.VideoCapture(str(tmp))
    written = int(reader.get(cv2.CAP_PROP_FRAME_COUNT)) if reader.isOpened() else 0
    reader.release()
    if written != len(frames):
        code = errno.ENOSPC if os.statvfs(path.parent).f_bavail == 0 else errno.EIO  # before the space is freed
        tmp.unlink(missing_ok=True)
        raise OSError(
            code,
            f"cannot write video {path}: {os.strerror(code)} ({written} of {len(frames)} frames); no partial video is left",
        )
    tmp.replace(path)  # a video is either whole or absent
    return path
