"""Diagnose a finished (or checkpointed) run: how sharp its dynamics loss is, and how far off its values are.

From the run's checkpoint (which must hold its replay buffer, ``save_buffer=true``), on named
splits of whole windows (``flatwm.diagnostics.splits``: ``train``, what the run trained on, and
``common``, a held-out dataset shared by every run of the task):

* the top-k Hessian eigenvalues of the split's dynamics loss w.r.t. the dynamics weights (the
  paper's Table 8: TD-MPC2's consistency loss, *not* multiplied by ``consistency_coef``;
  TWISTER's dynamics KL on the TSSM), by Hessian-vector products of the loss over all of the
  split's batches, and beside it the spread of the own lambda_max of some of its batches;
* R1 of the split's loss (the paper's first-order sharpness, ``max_{||e|| <= rho} ||grad L(w + e)||^2``)
  at radius 0 and at each radius asked for, the same radii for every run so that arms compare;
* optionally its eigenvalue density by stochastic Lanczos quadrature (with a plot);
* (TD-MPC2) the open-loop latent and reward errors for ``k = 1..K`` on fixed windows of the split's
  episodes, spread evenly over every start, each window counted once
  (``flatwm.diagnostics.heldout``: the offline study's measure, so an online run's model compares
  with an offline one's).

And the computable terms of the paper's Theorem 1 (TD-MPC2), on fresh greedy episodes of the
evaluated policy (the checkpoint's agent, ``eval_mode``; environment and torch seeded with
``seed``, so every run of a task meets the same initial states): L-hat the mean one-step latent
error on their transitions, R1 of that loss at the run's training radius and at every radius
asked for, M_loss the largest per-transition error, n the transitions; beside them |V - V-hat|
measured on the same episodes. The capacity term Omega is not computable from a run and is
omitted: these are the bound's computable part, not a bound. Writes ``diagnostics.json``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flatwm.agents import agent_module
from flatwm.config import at_least, check_value, from_dict
from flatwm.diagnostics._params import param_list
from flatwm.diagnostics.density import density, hessian_spectrum_slq
from flatwm.diagnostics.heldout import fixed_windows, rollout_errors
from flatwm.diagnostics.hessian import hessian_top_eigen, hessian_top_eigenvalues
from flatwm.diagnostics.sharpness import r1_by_radius
from flatwm.diagnostics.splits import (
    Split,
    collect_common,
    common_path,
    common_split,
    episode_batches,
    load_common,
    train_split,
)
from flatwm.nn import cpu_kernels
from flatwm.train import checkpoint
from flatwm.train.checkpoint import UNREADABLE, unreadable
from flatwm.train.loop import evaluate, git_revision
from flatwm.train.run import setup
from flatwm.train.seeding import set_seed

OUTPUT = "diagnostics.json"
SPLITS = ("train", "common")
COMPUTABLE_PART = "the bound's computable part (Omega omitted)"


def invalid_radii(radii: tuple[float, ...] | list[float]) -> list[float]:
    """The radii R1 cannot be measured at: any that is not a finite number >= 0."""
    return [r for r in radii if not (isinstance(r, (int, float)) and math.isfinite(r) and r >= 0)]


def output_name(checkpoint_name: str = checkpoint.CHECKPOINT) -> str:
    """Where the diagnosis of a run's ``checkpoint_name`` goes: ``diagnostics.json`` for the run's
    checkpoint, ``diagnostics_<step>.json`` for a copy kept at a step (``checkpoint_<step>.pt``)."""
    if checkpoint_name == checkpoint.CHECKPOINT:
        return OUTPUT
    stem = Path(checkpoint_name).stem
    return f"diagnostics_{stem.removeprefix('checkpoint_')}.json"


def find_runs(path: Path, checkpoint_name: str = checkpoint.CHECKPOINT) -> list[Path]:
    """A run directory, or every run directory below a sweep's folder with ``checkpoint_name``."""
    if (path / checkpoint_name).exists():
        return [path]
    runs = sorted(p.parent for p in path.rglob(checkpoint_name))
    if not runs:
        raise FileNotFoundError(f"no {checkpoint_name} in {path} or below it")
    return runs


def _loss_description(agent_name: str, cfg: Any) -> str:
    if agent_name == "tdmpc2":
        return (
            f"TD-MPC2's consistency loss over the horizon {cfg.horizon} (latent MSE, weights rho^t, rho={cfg.rho}), "
            f"w.r.t. the dynamics weights with the encoder's outputs held fixed; not multiplied by "
            f"consistency_coef={cfg.consistency_coef}, so the trained objective's curvature is that times this"
        )
    return "TWISTER's dynamics KL (posterior modes held fixed, no free nats) w.r.t. the TSSM weights"


def split_curvature(
    agent: Any,
    split: Split,
    k: int,
    max_iter: int,
    seed: int,
    slq: bool,
    spread_batches: int = 8,
    radii: tuple[float, ...] = (),
) -> dict[str, Any]:
    """lambda_max (top ``k``) of the split's weighted loss, the loss, the own lambda_max of
    ``spread_batches`` of its batches, evenly spaced over it (all of them if it has fewer), and R1
    of the split's loss at radius 0 (``||grad||^2``) and at each of ``radii``."""
    parts = [agent.dynamics_loss(b) for b in split.batches]
    params = param_list(parts[0][1])
    total = sum(split.weights)
    shares = [w / total for w in split.weights]

    def loss() -> torch.Tensor:
        return sum(c * fn() for c, (fn, _, _) in zip(shares, parts))

    eigen = hessian_top_eigen(loss, params, k=k, max_iter=max_iter, seed=seed)
    top = eigen.values
    chosen = sorted({round(i * (len(parts) - 1) / max(spread_batches - 1, 1)) for i in range(spread_batches)})
    per_batch = [hessian_top_eigenvalues(parts[i][0], params, k=1, max_iter=max_iter, seed=seed)[0] for i in chosen]
    with torch.no_grad():
        value = float(loss())
    # R1 at the radii asked for, the same for every run (a run's own training radius is not
    # comparable across arms; Theorem 1's terms below carry it)
    r1 = r1_by_radius(loss, params, (0.0, *radii), seed)
    out: dict[str, Any] = {
        "definition": split.definition,
        **split.info,
        "batches": len(parts),
        "loss": value,
        "hessian_top_eigenvalues": top,
        "lambda_max": top[0],
        "lanczos": {"residuals": eigen.residuals, "iterations": eigen.iterations, "converged": eigen.converged},
        "per_batch_lambda_max": per_batch,
        "spread_batches": chosen,
        "per_batch_spread": {
            "mean": float(np.mean(per_batch)),
            "std": float(np.std(per_batch, ddof=1)) if len(per_batch) > 1 else None,
            "min": float(np.min(per_batch)),
            "max": float(np.max(per_batch)),
        },
        "r1": r1,
    }
    if slq:
        nodes, weights = hessian_spectrum_slq(loss, params, steps=min(max_iter, 80), probes=2, seed=seed)
        lo, hi = float(nodes.min()), float(nodes.max())
        pad = 0.05 * (hi - lo + 1e-12)
        grid = np.linspace(lo - pad, hi + pad, 400)
        sigma = max((hi - lo) / 100, 1e-8)
        out["slq"] = {
            "nodes": nodes.tolist(),
            "weights": weights.tolist(),
            "grid": grid.tolist(),
            "density": density(nodes, weights, grid, sigma).tolist(),
            "sigma": sigma,
        }
    return out


def theorem_terms(agent: Any, env: Any, cfg: Any, episodes: int, radii: list[float], seed: int) -> dict[str, Any]:
    """Theorem 1's computable terms on ``episodes`` fresh greedy episodes of the agent."""
    set_seed(seed)
    recorded: list[dict[str, torch.Tensor]] = []
    summary, values = evaluate(agent, env, episodes, agent.discount, record=recorded)
    batches = [b for ep in recorded for b in episode_batches(ep, 1, cfg.batch_size)]
    parts = [agent.dynamics_loss(b) for b in batches]
    params = parts[0][1]
    errors = torch.cat([p[2] for p in parts])
    n = int(errors.numel())

    def one_step() -> torch.Tensor:  # the mean one-step latent error over all n transitions
        return sum(fn() * (e.numel() / n) for fn, _, e in parts)

    r1 = r1_by_radius(one_step, params, radii)
    l_hat, m_loss = float(errors.mean()), float(errors.max())
    return {
        "name": COMPUTABLE_PART,
        "omitted": "the capacity term Omega of the paper's Theorem 1 is not computable from a run",
        "episodes": episodes,
        "seed": seed,
        "loss": "one-step latent MSE (mean over latent dims) on the episodes' transitions, encoder outputs fixed",
        "l_hat": l_hat,
        "r1": r1,
        "training_radius": float(cfg.sam.rho),
        "r1_at_training_radius": r1[f"{float(cfg.sam.rho):g}"],
        "m_loss": m_loss,
        "n": n,
        "sqrt_m_loss_over_n": math.sqrt(m_loss / n),
        "gamma": float(agent.discount),
        "return": summary["episode_reward"],
        "value_error": {"mean_abs_error": summary["value_abs_error"], "per_episode": values},
    }


def computed_with() -> dict[str, Any]:
    """What computed a diagnosis: flatwm's version and git revision, the CPU, and whether the fused
    CPU kernels ran (their double backward is exact from flatwm 0.2.0 on; before, it was biased
    wherever weights are shared, as in the dynamics rollout: docs/cpu-kernels.md)."""
    import flatwm

    return {
        "flatwm": flatwm.__version__,
        "git_revision": git_revision(),
        "cpu": cpu_kernels.cpu_model(),
        "cpu_kernels": cpu_kernels.library() is not None,
    }


def check_settings(
    *,
    splits: Sequence[str],
    radii: Sequence[float],
    k: int,
    max_iter: int,
    common_episodes: int,
    theorem_episodes: int,
    spread_batches: int,
    open_loop: int,
    open_loop_windows: int,
    label: Callable[[str], str] = str,
) -> None:
    """Refuse, naming the first bad one (``label(name)``: as the caller spells it), settings that
    would fail every run alike: ``flatwm diagnose`` checks them once, before it reads a run."""
    bad_radii = invalid_radii(radii)
    if bad_radii:
        raise ValueError(f"R1 radii must be finite and >= 0, got {bad_radii}")
    bad = [s for s in splits if s not in SPLITS]
    if bad or not splits:
        raise ValueError(f"{label('splits')} must be some of {list(SPLITS)}, got {list(splits)}")
    least = {
        "k": (k, at_least(1)),
        "max_iter": (max_iter, at_least(k)),  # checked after k, so k is a valid count by then
        "theorem_episodes": (theorem_episodes, (lambda v: v >= 0, ">= 0 (0: none)")),
        "spread_batches": (spread_batches, at_least(1)),
        "open_loop": (open_loop, (lambda v: v >= 0, ">= 0 (0: none)")),
        "open_loop_windows": (open_loop_windows, at_least(1)),
    }
    if "common" in splits:  # the episodes a missing common dataset is collected with
        least["common_episodes"] = (common_episodes, at_least(1))
    for name, (value, rule) in least.items():
        check_value(label(name), value, rule, integer=True)


def diagnose_run(
    run_dir: Path,
    splits: tuple[str, ...] = ("train",),
    common: Path | None = None,
    common_episodes: int = 2,
    common_seed: int = 0,
    k: int = 3,
    radii: tuple[float, ...] = (),
    max_iter: int = 100,
    slq: bool = False,
    theorem_episodes: int = 1,
    seed: int = 0,
    spread_batches: int = 8,
    checkpoint_name: str = checkpoint.CHECKPOINT,
    open_loop: int = 16,
    open_loop_windows: int = 1024,
) -> dict[str, Any]:
    """Diagnose ``run_dir``'s ``checkpoint_name`` on ``splits`` into :func:`output_name`; ``common``
    is the folder of the common datasets (one file per task, collected there with
    ``common_episodes`` and ``common_seed`` when missing); ``open_loop`` the longest open-loop
    horizon K measured on ``open_loop_windows`` windows (0: none)."""
    check_settings(
        splits=splits,
        radii=radii,
        k=k,
        max_iter=max_iter,
        common_episodes=common_episodes,
        theorem_episodes=theorem_episodes,
        spread_batches=spread_batches,
        open_loop=open_loop,
        open_loop_windows=open_loop_windows,
    )
    if "common" in splits and common is None:
        raise ValueError("the common split needs the folder of the common datasets (--common DIR)")
    path = run_dir / checkpoint_name
    try:
        state = checkpoint.load(path)
    except UNREADABLE as err:
        raise ValueError(unreadable(path, err)) from None
    if state["buffer"] is None:
        raise ValueError(
            f"{run_dir} was trained with save_buffer=false: its checkpoint has no replay data to diagnose on"
        )
    saved = dict(state["config"])
    module = agent_module(saved["agent"])
    cfg = from_dict(module.Config, {**saved, "device": "cpu", "seed": seed})
    env, agent, _ = setup(cfg)
    try:
        checkpoint.check_env_layout(state, env, path)
        agent.load_state_dict(state["agent"])
        agent.model.eval()
        result: dict[str, Any] = {
            "run_dir": str(run_dir),
            "checkpoint": checkpoint_name,
            "task": cfg.task,
            "seed": int(saved["seed"]),
            "step": state["loop"]["step"],
            "sam": saved["sam"],
            "loss": _loss_description(saved["agent"], cfg),
            "computed_with": computed_with(),
            "splits": {},
        }
        for name in splits:
            if name == "train":
                split = train_split(cfg, state, env.max_episode_steps)
                episodes = list(state["buffer"].get("episodes", []))
            else:
                assert common is not None
                path = common_path(common, cfg.task)
                data = (
                    load_common(path, cfg.task)
                    if path.exists()
                    else collect_common(cfg.task, path, common_episodes, common_seed, cfg.env_import)
                )
                if "episodes" not in state["buffer"]:
                    raise ValueError(f"the common split is defined for episode replays (TD-MPC2), not {saved['agent']}")
                split = common_split(data, cfg.horizon, cfg.batch_size, path)
                episodes = data["episodes"]
            result["splits"][name] = split_curvature(agent, split, k, max_iter, seed, slq, spread_batches, radii)
            if open_loop and episodes:
                result["splits"][name]["open_loop"] = open_loop_errors(agent, episodes, open_loop, open_loop_windows)
            if slq:
                suffix = output_name(checkpoint_name).removeprefix("diagnostics").removesuffix(".json")
                density = run_dir / f"hessian_density_{name}{suffix}.png"
                _plot_density(density, result["splits"][name]["slq"], cfg.task, name)
        if theorem_episodes > 0 and "episodes" not in state["buffer"]:
            result["theorem1_not_computed"] = f"Theorem 1's terms are computed for TD-MPC2 runs, not {saved['agent']}"
        elif theorem_episodes > 0:
            wanted = sorted({float(cfg.sam.rho), *radii})
            result["theorem1"] = theorem_terms(agent, env, cfg, theorem_episodes, wanted, seed)
    finally:
        env.close()
    (run_dir / output_name(checkpoint_name)).write_text(json.dumps(result, indent=2) + "\n")
    return result


def open_loop_errors(agent: Any, episodes: list[dict[str, torch.Tensor]], horizon: int, windows: int) -> dict[str, Any]:
    """The open-loop latent MSE and mean absolute reward error for ``k = 1..horizon`` on ``windows``
    windows of ``episodes`` spread evenly over every start (fewer where fewer exist)."""
    try:
        fixed = fixed_windows(episodes, horizon, windows)
    except ValueError as err:  # episodes shorter than the horizon: say so in the output, measure the rest
        return {"not_computed": str(err)}
    errors = rollout_errors(agent, fixed)
    return {
        "definition": f"the dynamics rolled k = 1..{horizon} steps from the encoded z_t under the logged actions, "
        "against the encoded z_(t+k) (MSE over latent dims); the reward error |R - r| along the same rollout",
        "windows": fixed.count,
        "latent": errors["latent"],
        "reward": errors["reward"],
    }


def _plot_density(path: Path, slq: dict[str, Any], task: str, split: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the plot is optional: pip install 'flatwm[report]'
        return
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.semilogy(slq["grid"], np.maximum(slq["density"], 1e-12))
    ax.set_xlabel("eigenvalue of the dynamics-loss Hessian")
    ax.set_ylabel("density (SLQ)")
    ax.set_title(f"{task}, {split} split")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
