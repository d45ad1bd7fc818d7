"""What else could move returns at rho -> 0 (issue 28, item 4): ways a SAM implementation can change
TD-MPC2's update besides the perturbation itself, each written here as a change to flatwm's update
(in this script's worker processes only: never a library default), and trained offline at the
paper's smallest radius, rho = 1e-8, on the design of ``../offline-mechanism/spec-tiny-radii.yaml``
(walker-run, random-action data, 1,500 updates, batch 64, 3 seeds), whose runs at rho = 0 and at
1e-8 with flatwm's own SAM are the baselines.

The variants (``VARIANTS``):
- ``two_steps``: the optimizer steps twice per update with the same gradient (an implementation
  that also steps the base optimizer in its ascent pass): Adam's moments and bias correction
  advance twice, and each update moves the weights about twice as far;
- ``accumulate``: the ascent pass's gradient, of the weighted consistency term at w, is left in the
  dynamics' ``.grad`` and added to the SAM gradient (``zero_grad`` forgotten between the passes):
  the dynamics see the consistency term twice, beside unchanged reward and value terms;
- ``clip_separately``: the dynamics' gradient is clipped to ``grad_clip_norm`` on its own and the rest
  of the world model's on its own, instead of one norm over the whole world model;
- ``redraw``: the second pass is the whole loss at w + e with new random draws (the Q-heads'
  dropout, the TD targets' policy noise), and its gradient trains every world-model weight (a
  full-loss SAM whose second pass does not replay the first's draws);
- ``ema_twice``: the Q-heads' target networks take their soft update twice per update (an update
  routine called once per pass), so the targets track the online heads about twice as fast;
- ``lr_doubled``: not a SAM implementation's change but the reference for ``two_steps``: the world
  model's Adam learning rates doubled (6e-4, the encoder's 0.3 of it), the policy's unchanged, so
  it tells whether a second step acts as more than a doubled world-model step size (two Adam steps
  on one gradient also advance the moments and the bias correction twice).

    python docs/results/rho-zero/variants.py run --out RUNS [--variants two_steps,...] [--seeds 1,2,3] [--workers 2]
    python docs/results/rho-zero/variants.py summary --out RUNS --baselines TINY_RADII_RUNS > docs/results/rho-zero/summary.md

Run from the repository root (the design's ``data_dir`` is relative to it). A run with a
``final.json`` is complete and skipped; any other is started again from its first update.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

RHO = 1e-8
DESIGN: dict[str, Any] = {
    "task": "dmc/walker-run",
    "dataset": "random",
    "data_dir": "docs/results/offline-mechanism/data",
    "heldout_episodes": 2,
    "model_size": 1,
    "batch_size": 64,
    "updates": 1500,
    "log_freq": 250,
    "metric_windows": 1024,
    "curvature_windows": 512,
    "lanczos_iter": 40,
    "r1_radii": [1.0e-3, 1.0e-2],
    "progress": False,
    "threads": 1,
    "sam.rho": RHO,
}
VARIANTS = ("two_steps", "accumulate", "clip_separately", "redraw", "ema_twice", "lr_doubled")
QUANTITIES = (
    "heldout_consistency",
    "heldout_latent_16",
    "heldout_value_mae",
    "heldout_value_centred_mae",
    "train_consistency",
    "heldout_lambda_max",
)


def patched_update(variant: str):  # noqa: ANN201
    """flatwm's TDMPC2Agent.update with ``variant``'s change (see the module's docstring)."""
    import torch

    from flatwm.optim.sam import perturbed, term_perturbation, weighted_sum

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:  # noqa: ANN001
        cfg, m = self.cfg, self.model
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        m.train()
        dyn = dict(m.component("dynamics").named_parameters())
        if variant == "redraw":
            terms, first = self._model_losses(batch, None)
            scales = self._scales(terms)
            flat = self._params(("dynamics",))
            e = term_perturbation(scales["consistency"] * terms["consistency"], flat, cfg.sam.rho)
            again, _ = self._model_losses(batch, perturbed(flat, e))  # fresh draws: nothing replayed
            total = weighted_sum(again, scales)
            cache = first  # the policy learns on the latents at w, as in every other update
            sam_stats: dict[str, float] = {}
        else:
            total, terms, cache, sam_stats = self.world_model_objective(batch)
        ascent = None
        if variant == "accumulate":
            scale = self._scales(terms)["consistency"]
            ascent = torch.autograd.grad(scale * terms["consistency"], list(dyn.values()), retain_graph=True)
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        if ascent is not None:
            for p, g in zip(dyn.values(), ascent):
                p.grad = g if p.grad is None else p.grad + g
        if variant == "clip_separately":
            ids = {id(p) for p in dyn.values()}
            rest = [p for p in m.parameters() if id(p) not in ids]
            grad_norm = torch.nn.utils.clip_grad_norm_(list(dyn.values()), cfg.grad_clip_norm)
            torch.nn.utils.clip_grad_norm_(rest, cfg.grad_clip_norm)
        else:
            grad_norm = torch.nn.utils.clip_grad_norm_(m.parameters(), cfg.grad_clip_norm)
        if variant == "lr_doubled" and not getattr(self, "lr_doubled", False):
            for group in self.optim.param_groups:  # the world model's groups only: pi_optim is apart
                group["lr"] *= 2
            self.lr_doubled = True
        self.optim.step()
        if variant == "two_steps":
            self.optim.step()
        pi_info = self._update_pi(cache["zs"].detach())
        sam_stats.update(pi_info.pop("sam", {}))
        m.soft_update_target_Q(cfg.tau)
        if variant == "ema_twice":
            m.soft_update_target_Q(cfg.tau)
        m.eval()
        self.updates += 1
        info = {f"{k}_loss": float(v.detach()) for k, v in terms.items()}
        info.update(total_loss=float(total.detach()), grad_norm=float(grad_norm), **pi_info, **sam_stats)
        return info

    return update


def run_one(variant: str, seed: int, out: str) -> str:
    from flatwm.agents.tdmpc2 import TDMPC2Agent
    from flatwm.config import build
    from flatwm.train.offline import FINAL, OfflineConfig, train_offline

    run_dir = Path(out) / variant / f"seed{seed}"
    if (run_dir / FINAL).exists():
        return f"skipped {run_dir} (complete)"
    if run_dir.exists():  # no checkpoint survives to resume from: start the run again
        for f in run_dir.iterdir():
            if f.is_file():
                f.unlink()
    TDMPC2Agent.update = patched_update(variant)  # this worker process only
    cfg = build(OfflineConfig, {**DESIGN, "seed": seed, "run_dir": str(run_dir)})
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "variant.json").write_text(json.dumps({"variant": variant, "doc": __doc__.split("\n\n")[1]}, indent=2))
    train_offline(cfg)
    return f"finished {run_dir}"


def finals(root: Path) -> dict[str, dict[int, dict[str, float]]]:
    """variant -> seed -> final.json's last row (floats)."""
    out: dict[str, dict[int, dict[str, float]]] = {}
    for f in sorted(root.rglob("final.json")):
        final = json.loads(f.read_text())
        variant = (
            json.loads((f.parent / "variant.json").read_text())["variant"]
            if (f.parent / "variant.json").exists()
            else None
        )
        if variant is None:  # a baseline run: named by its radius
            variant = f"flatwm rho={float(final['sam']['rho']):g}"
        out.setdefault(variant, {})[int(final["seed"])] = {
            k: float(v) for k, v in final["last"].items() if v not in ("", None)
        }
    return out


def paired(x_runs: dict[int, dict[str, float]], ref: dict[int, dict[str, float]], q: str) -> tuple[float, float] | None:
    """(mean paired change / |reference mean|, two-tailed paired-t p) over the shared seeds; None under 2."""
    from scipy import stats

    seeds = sorted(set(x_runs) & set(ref))
    if len(seeds) < 2 or x_runs is ref:
        return None
    x = [x_runs[s].get(q, math.nan) for s in seeds]
    x0 = [ref[s].get(q, math.nan) for s in seeds]
    d = [a - b for a, b in zip(x, x0)]
    rel = sum(d) / len(d) / abs(sum(x0) / len(x0))
    return rel, (float(stats.ttest_rel(x, x0).pvalue) if any(d) else 1.0)


def summary(out: Path, baselines: Path) -> str:
    from flatwm.report.stats import benjamini_hochberg, holm

    runs = {**finals(baselines), **finals(out)}
    base = runs.get("flatwm rho=0")
    if not base:
        raise SystemExit(f"no radius-0 run under {baselines}")
    plain = runs.get(f"flatwm rho={RHO:g}", {})
    rows = []
    for variant in [f"flatwm rho={RHO:g}", *VARIANTS]:
        for q in QUANTITIES if variant in runs else ():
            rows.append((variant, q, paired(runs[variant], base, q), paired(runs[variant], plain, q)))
    # the family: every test against radius 0 (the question asked of each variant)
    tested = [i for i, r in enumerate(rows) if r[2] is not None]
    raw = [rows[i][2][1] for i in tested]
    adjusted = dict(zip(tested, zip(holm(raw), benjamini_hochberg(raw))))
    lines = [
        f"Against radius 0: {len(raw)} tests, one family; Holm and Benjamini-Hochberg over it.",
        "",
        "| variant | quantity | seeds | change against radius 0 | two-tailed p | Holm | BH | against flatwm at 1e-8 | two-tailed p |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def cell(t: tuple[float, float] | None) -> list[str]:
        return ["-", "-"] if t is None else [f"{100 * t[0]:+.2f}%", f"{t[1]:.2g}"]

    for i, (variant, q, vs0, vs_plain) in enumerate(rows):
        h, b = (f"{a:.2g}" for a in adjusted[i]) if i in adjusted else ("-", "-")
        c0 = cell(vs0)
        lines.append(
            f"| {variant} | {q} | {len(runs[variant])} | {c0[0]} | {c0[1]} | {h} | {b} | "
            + " | ".join(cell(vs_plain))
            + " |"
        )
    if "two_steps" in runs and "lr_doubled" in runs:
        lines += [
            "",
            "two_steps against lr_doubled (does a second Adam step act as more than a doubled step size?):",
            "",
            "| quantity | change | two-tailed p |",
            "|---|---|---|",
        ]
        for q in QUANTITIES:
            c = cell(paired(runs["two_steps"], runs["lr_doubled"], q))
            lines.append(f"| {q} | {c[0]} | {c[1]} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=("run", "summary"))
    parser.add_argument("--out", type=Path, required=True, help="where the variants' runs go")
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    parser.add_argument("--seeds", default="1,2,3")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--baselines", type=Path, help="summary: the spec-tiny-radii sweep's runs (rho 0 and 1e-8)")
    args = parser.parse_args()
    if args.command == "summary":
        if args.baselines is None:
            parser.error("summary needs --baselines")
        print(summary(args.out, args.baselines), end="")
        return 0
    variants = [v for v in args.variants.split(",") if v]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        parser.error(f"--variants {','.join(bad)}: expected some of {', '.join(VARIANTS)}")
    jobs = [(v, int(s), str(args.out)) for v in variants for s in args.seeds.split(",")]
    import multiprocessing as mp

    with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn")) as pool:
        for line in pool.map(run_one, *zip(*jobs)):
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
