"""Diagnose every run of a study twice on the same weights: with this flatwm (exact curvature
through the fused CPU kernels) and with an earlier flatwm whose double backward was biased
(b635f1a or before, from a git worktree). The difference is the kernel's bias alone, with
training noise held fixed.

    python docs/results/kernel-fix/rediagnose.py RUNS --old-src /path/worktree-b635f1a/src \\
        --workers 2 -- --splits train,common --common RUNS/common --slq --max-iter 40 --spread-batches 4

Everything after ``--`` goes to ``flatwm diagnose`` for both versions. Each run directory (one
with a checkpoint.pt) gets ``diagnostics.json`` from this flatwm and ``diagnostics_biased.json``
from the earlier one, computed in a scratch copy of the run, so that neither overwrites the other.
Only finished runs are diagnosed, and a run whose two files both exist is skipped, so the script
can run beside the sweep and again after it. ``--summary`` writes the CSV
of both versions' numbers side by side (``bias.csv`` beside this script by default).

``--offline`` takes ``flatwm offline`` runs instead (a ``final.json`` and the final ``checkpoint.pt``):
each version measures the run's end-of-training curvature again (lambda_max and R1 on both splits,
as ``flatwm offline`` does after its last update) into ``curvature.json`` and
``curvature_biased.json``; the fixed version's numbers are checked against the run's own
``final.json``, which the same code wrote. Run it from the directory the runs' ``data_dir`` is
relative to (the repository root for the study's runs)::

    python docs/results/kernel-fix/rediagnose.py RUNS --offline --old-src /path/worktree-b635f1a/src \
        --summary docs/results/kernel-fix/bias-walker-3000.csv
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

HERE = Path(__file__).parent


def runs_under(root: Path) -> list[Path]:
    """The finished runs below ``root``: a checkpoint that says its run is complete (a run still
    training has a checkpoint too)."""
    from flatwm.train import checkpoint

    return sorted(
        p.parent for p in root.rglob(checkpoint.CHECKPOINT) if checkpoint.load(p, mmap=True)["loop"]["complete"]
    )


def diagnose(run: Path, old_src: Path, args: list[str]) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    fixed, biased = run / "diagnostics.json", run / "diagnostics_biased.json"
    if not fixed.exists():
        subprocess.run([sys.executable, "-m", "flatwm", "diagnose", str(run), *args], env=env, check=True)
    if not biased.exists():
        with tempfile.TemporaryDirectory() as tmp:
            copy = Path(tmp) / run.name
            copy.mkdir()
            for f in run.iterdir():
                if f.is_file() and not f.name.startswith(("diagnostics", "hessian_density", "checkpoint")):
                    shutil.copy2(f, copy / f.name)
            _without_newer_keys(run, copy)
            old = {**env, "PYTHONPATH": str(old_src)}
            subprocess.run([sys.executable, "-m", "flatwm", "diagnose", str(copy), *args], env=old, check=True)
            shutil.copy2(copy / "diagnostics.json", biased)
    return str(run)


# measures one offline run's end-of-training curvature in a scratch directory (the run's own files are
# only read) and prints it as JSON; run with each version's src first on sys.path
OFFLINE_CURVATURE = """
import json, sys, tempfile
from pathlib import Path
from flatwm.config import from_dict
from flatwm.train import checkpoint
from flatwm.config import flat_keys
from flatwm.train.offline import ONLINE_ONLY, OfflineConfig, OfflineTrainer
run = Path(sys.argv[1])
state = checkpoint.load(run / checkpoint.CHECKPOINT)
# only the keys this version knows (later ones change how a run computes, not what), and the online
# loop's keys at their defaults (b635f1a refuses a saved config's resolved buffer_size)
known = {k.split(".")[0] for k in flat_keys(OfflineConfig)}
saved = {k: v for k, v in state["config"].items() if k in known and k not in ONLINE_ONLY}
cfg = from_dict(OfflineConfig, saved)
with tempfile.TemporaryDirectory() as tmp:
    trainer = OfflineTrainer(cfg, Path(tmp))
    trainer.agent.load_state_dict(state["agent"])
    trainer.agent.model.eval()
    print(json.dumps(trainer.curvature()))
"""


def offline_runs_under(root: Path) -> list[Path]:
    """The finished offline runs below ``root`` that kept their checkpoint."""
    return sorted(p.parent for p in root.rglob("final.json") if (p.parent / "checkpoint.pt").exists())


def remeasure_offline(run: Path, old_src: Path) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    code = OFFLINE_CURVATURE
    for name, src in (("curvature.json", None), ("curvature_biased.json", old_src)):
        if (run / name).exists():
            continue
        run_env = env if src is None else {**env, "PYTHONPATH": str(src)}
        out = subprocess.run(
            [sys.executable, "-c", code, str(run)], env=run_env, check=True, capture_output=True, text=True
        )
        (run / name).write_text(json.dumps(json.loads(out.stdout.strip().splitlines()[-1]), indent=2) + "\n")
    return str(run)


def offline_rows(root: Path) -> list[dict[str, Any]]:
    out = []
    for run in offline_runs_under(root):
        try:
            fixed = json.loads((run / "curvature.json").read_text())
            biased = json.loads((run / "curvature_biased.json").read_text())
        except FileNotFoundError:
            continue
        logged = json.loads((run / "final.json").read_text())["last"]
        for key in sorted(k for k in fixed if "lambda_max" in k or "_r1_" in k):
            a, b = fixed[key], biased[key]
            out.append(
                {
                    "run": str(run.relative_to(root)),
                    "quantity": key,
                    "exact": a,
                    "biased": b,
                    "bias_rel": b / a - 1 if a else float("nan"),
                    # the run's own end-of-training value, written by the same (fixed) code
                    "logged": float(logged[key]) if key in logged and logged[key] != "" else float("nan"),
                }
            )
            row = out[-1]
            # the fixed code measuring the same weights again gives what the run logged (Lanczos's
            # stopping tolerance is 1e-4 of the eigenvalue; threads reorder float sums)
            row["matches_logged"] = abs(row["exact"] - row["logged"]) <= 1e-4 * abs(row["logged"])
    return out


# run config keys that came into flatwm after the earlier version, which would refuse them: each
# only changes how a run computes, not what (cpu_kernels: the eager blocks or the fused ones)
NEWER_KEYS = ("cpu_kernels", "preempt_signal", "keep_checkpoints")


def _without_newer_keys(run: Path, copy: Path) -> None:
    """The run's checkpoint and config.json in ``copy``, less NEWER_KEYS."""
    import torch

    state = torch.load(run / "checkpoint.pt", weights_only=False)
    state["config"] = {k: v for k, v in state["config"].items() if k not in NEWER_KEYS}
    torch.save(state, copy / "checkpoint.pt")
    cfg = json.loads((run / "config.json").read_text())
    (copy / "config.json").write_text(json.dumps({k: v for k, v in cfg.items() if k not in NEWER_KEYS}, indent=2))


def rows(root: Path) -> list[dict[str, Any]]:
    out = []
    for run in runs_under(root):
        try:
            fixed = json.loads((run / "diagnostics.json").read_text())
            biased = json.loads((run / "diagnostics_biased.json").read_text())
        except FileNotFoundError:
            continue
        name = str(run.relative_to(root))
        for split in fixed["splits"]:
            a, b = fixed["splits"][split], biased["splits"][split]
            out.append(
                {
                    "run": name,
                    "quantity": f"lambda_max[{split}]",
                    "exact": a["lambda_max"],
                    "biased": b["lambda_max"],
                    "bias_rel": b["lambda_max"] / a["lambda_max"] - 1,
                }
            )
        if "theorem1" in fixed:
            for key in ("r1_at_training_radius",):
                a, b = fixed["theorem1"][key], biased["theorem1"][key]
                out.append({"run": name, "quantity": key, "exact": a, "biased": b, "bias_rel": b / a - 1})
    return out


def main() -> None:
    argv = sys.argv[1:]
    rest = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path, help="a folder of run directories (a sweep's)")
    parser.add_argument("--old-src", type=Path, required=True, help="the earlier flatwm's src folder")
    parser.add_argument("--workers", type=int, default=2, help="runs diagnosed at a time")
    parser.add_argument("--summary", type=Path, default=HERE / "bias.csv", help="where the side-by-side CSV goes")
    parser.add_argument("--offline", action="store_true", help="the runs are flatwm offline runs (see above)")
    args = parser.parse_args(own)
    if not (args.old_src / "flatwm").is_dir():
        parser.error(f"--old-src {args.old_src}: no flatwm package there (give a worktree's src folder)")
    if args.offline:
        runs = offline_runs_under(args.runs)
        if not runs:
            parser.error(f"{args.runs}: no offline run (final.json beside a checkpoint.pt) under it")
        with ThreadPoolExecutor(args.workers) as pool:
            for done in pool.map(lambda r: remeasure_offline(r, args.old_src), runs):
                print(f"measured {done}", flush=True)
        table = offline_rows(args.runs)
        with args.summary.open("w", newline="") as f:
            writer = csv.DictWriter(
                f, fieldnames=["run", "quantity", "exact", "biased", "bias_rel", "logged", "matches_logged"]
            )
            writer.writeheader()
            writer.writerows(table)
        off = [r for r in table if not r["matches_logged"]]
        print(f"wrote {args.summary} ({len(table)} rows; {len(off)} differ from the runs' own logged values)")
        return
    runs = runs_under(args.runs)
    if not runs:
        parser.error(f"{args.runs}: no run directory with a checkpoint.pt under it")
    # one run of each task first, alone: it collects the task's common dataset, if that is asked
    # for and missing, which the others then read
    firsts = {run.relative_to(args.runs).parts[0]: run for run in reversed(runs)}
    for run in firsts.values():
        print(f"diagnosed {diagnose(run, args.old_src, rest)}", flush=True)
    others = [run for run in runs if run not in firsts.values()]
    with ThreadPoolExecutor(args.workers) as pool:
        for done in pool.map(lambda r: diagnose(r, args.old_src, rest), others):
            print(f"diagnosed {done}", flush=True)
    table = rows(args.runs)
    with args.summary.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["run", "quantity", "exact", "biased", "bias_rel"])
        writer.writeheader()
        writer.writerows(table)
    print(f"wrote {args.summary} ({len(table)} rows)")


if __name__ == "__main__":
    main()
