"""Where SAM attaches inside an agent: one config, one function that applies it.

An agent names its parameter groups and loss terms; :func:`sam_loss` decides, from
:class:`SAMConfig`, whether this update perturbs (``rho`` and ``every``), and how the perturbed
point is evaluated (``mode``):

* ``term``: only the target term(s) are re-evaluated at ``w + e``; every other term keeps its
  value (and gradient) at ``w``. This is "SAM on the dynamics loss only", at the cost of one
  extra forward and backward of that term.
* ``full``: the whole loss is recomputed at ``w + e`` (``e`` still from the target terms, on the
  target parameters only), as a naive implementation that perturbs in place would do.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from flatwm.config import ConfigError, choose, option
from flatwm.optim.sam import perturbation_stats, perturbed, sam_objective, term_perturbation, weighted_sum

MODES = ("term", "full")


@dataclass
class SAMConfig:
    rho: float = option(
        0.0, "SAM radius on the target parameters; 0 turns SAM off; -1: the agent's default for the suite"
    )
    target: str = option("dynamics", "what SAM perturbs and which loss it sharpens (agent-specific choices)")
    mode: str = option("term", "term: re-evaluate only the target loss at w+e; full: recompute the whole loss there")
    adaptive: bool = option(False, "ASAM: scale the perturbation elementwise by |w| + eta")
    eta: float = option(0.0, "ASAM offset eta (T = |w| + eta)")
    every: int = option(1, "perturb on every k-th update only (plain updates between)")

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rho) and (self.rho >= 0 or self.rho == -1)):
            raise ConfigError(
                f"sam.rho must be a finite number >= 0 (0 = off) or -1 (the suite's default), got {self.rho!r}"
            )
        if not (math.isfinite(self.eta) and self.eta >= 0):
            raise ConfigError(f"sam.eta must be a finite number >= 0, got {self.eta!r}")
        if self.every < 1:
            raise ConfigError(f"sam.every must be an integer >= 1, got {self.every!r}")
        choose("sam.mode", self.mode, MODES)

    def active(self, update: int) -> bool:
        """Whether update number ``update`` (0-based) perturbs."""
        if self.rho < 0:
            raise ValueError("sam.rho=-1 (the suite's default) must be resolved by the agent before training")
        return self.rho > 0 and update % self.every == 0


Terms = Mapping[str, Tensor]


def sam_loss(
    cfg: SAMConfig,
    update: int,
    losses: Terms,
    scales: Mapping[str, float],
    target_terms: Sequence[str],
    params: Mapping[str, Tensor],
    reevaluate_terms: Callable[[dict[str, Tensor]], Terms],
    reevaluate_all: Callable[[dict[str, Tensor]], Terms] | None = None,
) -> tuple[Tensor, dict[str, float]]:
    """The scalar to backpropagate for this update, and SAM's statistics (empty when idle).

    ``reevaluate_terms(p)`` returns the target terms with ``params`` replaced by ``p``;
    ``reevaluate_all(p)`` returns every term there (needed for ``mode='full'`` only).
    """
    weight = {k: float(scales.get(k, 1.0)) for k in losses}
    if not cfg.active(update):
        return weighted_sum(losses, weight), {}
    if cfg.mode == "term":
        return sam_objective(
            losses,
            list(target_terms),
            params,
            reevaluate_terms,
            cfg.rho,
            scales=weight,
            adaptive=cfg.adaptive,
            eta=cfg.eta,
        )
    if reevaluate_all is None:
        raise ValueError("sam.mode='full' needs reevaluate_all, which recomputes every loss term")
    sharpened = weighted_sum({k: losses[k] for k in target_terms}, weight)
    with torch.profiler.record_function("sam/ascent_gradient"):
        e = term_perturbation(sharpened, params, cfg.rho, adaptive=cfg.adaptive, eta=cfg.eta)
    with torch.profiler.record_function("sam/reevaluate"):
        again = dict(reevaluate_all(perturbed(params, e)))
    if set(again) != set(losses):
        raise KeyError(f"reevaluate_all returned terms {sorted(again)}, expected {sorted(losses)}")
    stats = perturbation_stats(e, {k: losses[k] for k in target_terms}, {k: again[k] for k in target_terms}, weight)
    return weighted_sum(again, weight), stats
