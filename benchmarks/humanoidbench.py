"""Environment steps per second of the HumanoidBench-style tasks with uniformly random actions
(control steps of 0.02 s, 10 physics steps each; resets counted), written to
``benchmarks/results/humanoidbench.json``. The official suite runs about 180-285 steps/s here.

    python benchmarks/humanoidbench.py [--steps 2000]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from flatwm.envs import make, task_names

RESULTS = Path(__file__).parent / "results" / "humanoidbench.json"


def steps_per_second(task: str, steps: int, seed: int = 0) -> float:
    env = make(task, seed)
    rng = np.random.default_rng(seed)
    env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        _, _, done, _ = env.step(torch.from_numpy(rng.uniform(-1, 1, env.action_dim)))
        if done:
            env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="random-action steps per task")
    parser.add_argument("--out", type=Path, default=RESULTS, help="where to write the JSON results")
    args = parser.parse_args()
    import mujoco

    result = {
        "benchmark": "humanoidbench env steps/s, random actions",
        "mujoco": mujoco.__version__,
        "machine": platform.machine(),
        "steps": args.steps,
        "steps_per_second": {t: steps_per_second(t, args.steps) for t in task_names("humanoidbench")},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    for task, sps in result["steps_per_second"].items():
        print(f"{task}: {sps:.0f} steps/s")


if __name__ == "__main__":
    main()
