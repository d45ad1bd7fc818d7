"""The 26 Atari-100k games, their ALE ROM names, and the random and human scores that human
normalisation uses (the standard values of the Atari-100k literature). No emulator needed."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from functools import cache
from importlib import resources


@dataclass(frozen=True)
class GameScores:
    game: str
    rom: str
    random: float
    human: float


@cache
def scores() -> dict[str, GameScores]:
    text = resources.files("flatwm.envs").joinpath("data/atari100k_scores.csv").read_text()
    rows = csv.DictReader(text.splitlines())
    return {r["game"]: GameScores(r["game"], r["rom"], float(r["random"]), float(r["human"])) for r in rows}


def human_normalised(game: str, score: float) -> float:
    """``(score - random) / (human - random)`` for one of the 26 games."""
    if game not in scores():
        raise KeyError(f"unknown Atari-100k game {game!r}; games: {', '.join(sorted(scores()))}")
    s = scores()[game]
    return (score - s.random) / (s.human - s.random)
