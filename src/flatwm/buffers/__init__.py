"""Replay buffers."""

from flatwm.buffers.episodes import EpisodeBuffer

__all__ = ["EpisodeBuffer"]
