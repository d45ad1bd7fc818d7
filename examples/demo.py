"""The main job, short: TD-MPC2 + SAM (on the dynamics loss) learns dm_control cartpole-swingup.

A real run of the published algorithm at model size 1 with the paper's DMC radius
(sam.rho=2.5e-5). One thing differs from the official schedule, and it is labelled: the *demo
preset* seeds with one episode of random actions, 500 steps, instead of max(1000, 5 x 500) =
2500, so that the return rises within 1000 steps: 500 random ones, the 500 pretraining updates,
500 planned ones. It evaluates once, at the end (one episode of MPPI costs about as much as 500
training steps' planning); the random-action episode is the return before learning. It then
prints each episode's return and the evaluation. Threads follow the cores other processes leave
free (threads=-1), so a busy machine slows it less.

    python examples/demo.py [--steps 1000] [--run-dir runs/demo-...] [key=value ...]
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

from flatwm.agents.tdmpc2 import TDMPC2Config
from flatwm.config import build, parse_overrides
from flatwm.train.run import train

DEMO_PRESET = {
    "task": "dmc/cartpole-swingup",
    "model_size": 1,
    "sam.rho": 2.5e-5,
    "seed_steps": 500,  # the demo preset's one change: official seeding would be 2500 steps
    "eval_first": False,  # the random seeding episode shows the return before learning
    "eval_episodes": 1,
    "checkpoint_freq": 0,
    "threads": -1,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1000, help="environment steps")
    parser.add_argument("--run-dir", type=Path, default=None, help="default: runs/demo-<date>-<time>")
    parser.add_argument("overrides", nargs="*", help="more key=value settings, as for flatwm train")
    args = parser.parse_args()
    run_dir = args.run_dir or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    cfg = build(
        TDMPC2Config,
        {
            **DEMO_PRESET,
            "steps": args.steps,
            "eval_freq": args.steps,
            "run_dir": str(run_dir),
            **parse_overrides(args.overrides),
        },
    )
    print(
        f"demo: TD-MPC2 + SAM (rho={cfg.sam.rho:g}, target={cfg.sam.target}) on {cfg.task}, {cfg.steps} steps -> {run_dir}"
    )
    train(cfg)
    with (run_dir / "train.csv").open(newline="") as f:
        episodes = list(csv.DictReader(f))
    with (run_dir / "eval.csv").open(newline="") as f:
        evals = list(csv.DictReader(f))
    print(f"\n{'step':>6s} {'episode':<28s} {'return':>8s} {'|V - V-hat|':>12s} {'wall s':>8s}")
    for row in episodes:
        step = int(row["step"])
        what = "training, random actions" if step <= cfg.seed_steps else "training, MPPI + exploration"
        print(f"{step:6d} {what:<28s} {float(row['episode_reward']):8.1f} {'':>12s} {float(row['elapsed_time']):8.0f}")
    for row in evals:
        print(
            f"{int(row['step']):6d} {'evaluation, MPPI':<28s} {float(row['episode_reward']):8.1f} "
            f"{float(row['value_abs_error']):12.2f} {float(row['elapsed_time']):8.0f}"
        )
    print(f"\nrun directory: {run_dir} (config.json, eval.csv, train.csv, value_error.csv, checkpoint.pt)")


if __name__ == "__main__":
    main()
