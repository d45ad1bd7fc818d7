"""Diagnose a finished (or checkpointed) run: how sharp its dynamics loss is, and how far off its values are.

From the run's checkpoint (which must hold its replay buffer, ``save_buffer=true``), on
``batches`` replay mini-batches: the top Hessian eigenvalues of the dynamics loss w.r.t. the
dynamics weights (the paper's Table 8; TD-MPC2's consistency loss, TWISTER's dynamics KL on the
TSSM), the first-order sharpness R1 at radius
``rho``, optionally the Hessian's eigenvalue density by stochastic Lanczos quadrature (with a
plot when matplotlib is installed), and the computable terms of the paper's value-error bound:

    gamma / (1 - gamma)^2 * (L_hat + R1 + sqrt(M_loss / n))

with L_hat the mean one-step latent prediction error on the diagnosed samples, M_loss the
largest one-step error seen there, and n the transitions in the replay buffer. The bound's
capacity term (Omega) is omitted: it is not computable from a run. Beside it, the measured mean
|V - V-hat| of the run's last evaluation (``value_error.csv``). Writes ``diagnostics.json``.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flatwm.agents import agent_module
from flatwm.config import from_dict
from flatwm.diagnostics.density import density, hessian_spectrum_slq
from flatwm.diagnostics.hessian import hessian_top_eigenvalues
from flatwm.diagnostics.sharpness import first_order_sharpness
from flatwm.experiments.local import UNREADABLE, unreadable
from flatwm.train import checkpoint
from flatwm.train.run import setup

OUTPUT = "diagnostics.json"


def find_runs(path: Path) -> list[Path]:
    """A run directory, or every run directory (one with a checkpoint) below a sweep's folder."""
    if (path / checkpoint.CHECKPOINT).exists():
        return [path]
    runs = sorted(p.parent for p in path.rglob(checkpoint.CHECKPOINT))
    if not runs:
        raise FileNotFoundError(f"no {checkpoint.CHECKPOINT} in {path} or below it")
    return runs


def _last_value_error(run_dir: Path) -> dict[str, float] | None:
    path = run_dir / "value_error.csv"
    if not path.exists():
        return None
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    last = max(int(r["step"]) for r in rows)
    errors = [float(r["abs_error"]) for r in rows if int(r["step"]) == last]
    return {"step": last, "mean_abs_error": float(np.mean(errors)), "episodes": len(errors)}


def diagnose_run(
    run_dir: Path,
    batches: int = 4,
    k: int = 3,
    rho: float = 0.05,
    max_iter: int = 100,
    slq: bool = False,
    seed: int = 0,
) -> dict[str, Any]:
    path = run_dir / checkpoint.CHECKPOINT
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
    cfg = from_dict(module.Config, {**saved, "device": "cpu"})
    env, agent, _ = setup(cfg)
    env.close()
    agent.load_state_dict(state["agent"])
    agent.model.eval()
    sample, n = module.replay(cfg, state["buffer"])
    rng = np.random.default_rng(seed)
    eigen, r1, one_step, slq_nodes, slq_weights = [], [], [], [], []
    for i in range(batches):
        loss_fn, params, errors = agent.dynamics_loss(sample(rng))
        eigen.append(hessian_top_eigenvalues(loss_fn, params, k=k, max_iter=max_iter, seed=seed + i))
        r1.append(first_order_sharpness(loss_fn, params, rho, seed=seed + i))
        one_step.append(errors)
        if slq:
            nodes, weights = hessian_spectrum_slq(loss_fn, params, steps=min(max_iter, 80), probes=1, seed=seed + i)
            slq_nodes.append(nodes[0])
            slq_weights.append(weights[0])
    errors = torch.cat(one_step)
    gamma = float(agent.discount)
    l_hat, m_loss, r1_mean = float(errors.mean()), float(errors.max()), float(np.mean(r1))
    generalisation = math.sqrt(m_loss / max(n, 1))
    result: dict[str, Any] = {
        "run_dir": str(run_dir),
        "task": cfg.task,
        "step": state["loop"]["step"],
        "sam": saved["sam"],
        "batches": batches,
        "batch_size": cfg.batch_size,
        "hessian_top_eigenvalues": eigen,
        "lambda_max_mean": float(np.mean([e[0] for e in eigen])),
        "lambda_max_sem": float(np.std([e[0] for e in eigen], ddof=1) / math.sqrt(batches)) if batches > 1 else None,
        "r1": {"rho": rho, "per_batch": r1, "mean": r1_mean},
        "bound": {
            "gamma": gamma,
            "l_hat": l_hat,
            "r1": r1_mean,
            "m_loss": m_loss,
            "n": n,
            "sqrt_m_loss_over_n": generalisation,
            "value_error_bound_without_omega": gamma / (1 - gamma) ** 2 * (l_hat + r1_mean + generalisation),
            "omitted": "the capacity term Omega of the paper's Theorem 1 is not computable from a run",
        },
        "measured_value_error": _last_value_error(run_dir),
    }
    if slq:
        nodes, weights = np.stack(slq_nodes), np.stack(slq_weights)
        lo, hi = float(nodes.min()), float(nodes.max())
        pad = 0.05 * (hi - lo + 1e-12)
        grid = np.linspace(lo - pad, hi + pad, 400)
        sigma = max((hi - lo) / 100, 1e-8)
        dens = density(nodes, weights, grid, sigma)
        result["slq"] = {
            "nodes": nodes.tolist(),
            "weights": weights.tolist(),
            "grid": grid.tolist(),
            "density": dens.tolist(),
            "sigma": sigma,
        }
        _plot_density(run_dir / "hessian_density.png", grid, dens, cfg.task)
    (run_dir / OUTPUT).write_text(json.dumps(result, indent=2) + "\n")
    return result


def _plot_density(path: Path, grid: np.ndarray, dens: np.ndarray, title: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the plot is optional: pip install 'flatwm[report]'
        return
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.semilogy(grid, np.maximum(dens, 1e-12))
    ax.set_xlabel("eigenvalue of the dynamics-loss Hessian")
    ax.set_ylabel("density (SLQ)")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
