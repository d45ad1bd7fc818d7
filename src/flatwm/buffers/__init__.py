"""Replay buffers: whole episodes (TD-MPC2) and the step stream (TWISTER)."""

from flatwm.buffers.episodes import EpisodeBuffer
from flatwm.buffers.stream import StreamBuffer

__all__ = ["EpisodeBuffer", "StreamBuffer"]
