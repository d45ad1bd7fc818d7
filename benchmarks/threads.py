"""TD-MPC2 (model size 1, cartpole-swingup shapes) under each OpenMP wait policy, idle and with one
core taken by a busy process: medians of update() and act(), each policy in a fresh interpreter
(libgomp reads the policy once, when torch loads), all in one script run. Written to
``benchmarks/results/threads.json``.

    python benchmarks/threads.py [--repeats 15]

flatwm sets no policy: measured here, PASSIVE was slower than libgomp's default both idle and
with a core taken (the JSON beside the results says by how much); one thread is what holds up
on a busy machine (``threads=1``, a sweep's ``--threads 1``), and ``threads=-1`` (the governor of
``flatwm.train.threads``, timed here as ``threads=-1``) chooses it when a core is taken.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "threads.json"
# libgomp's default (nothing set: spin a while, then sleep), always spinning, and sleeping at once
POLICIES = {"gomp-default": {}, "ACTIVE": {"OMP_WAIT_POLICY": "ACTIVE"}, "PASSIVE": {"OMP_WAIT_POLICY": "PASSIVE"}}

CHILD = r"""
import json, sys, statistics, time
import numpy as np, torch
from flatwm.bench import _filled_buffer
from flatwm.agents.tdmpc2 import TDMPC2Agent, TDMPC2Config
from flatwm.config import build
from flatwm.train.allocator import keep_freed_memory
threads, repeats = int(sys.argv[1]), int(sys.argv[2])
from flatwm.train import threads as governor
from flatwm.train.run import set_threads
set_threads(threads)
if governor._ACTIVE is not None:
    governor._ACTIVE.period = 1.0  # a short benchmark: re-decide every second
keep_freed_memory()
cfg = build(TDMPC2Config, {"task": "dmc/cartpole-swingup", "model_size": 1, "sam.rho": 0.0})
torch.manual_seed(0)
agent = TDMPC2Agent(cfg, 5, 1, 500, False, torch.device("cpu"))
buf, rng, obs = _filled_buffer(5, 1, cfg), np.random.default_rng(0), torch.randn(5)
out = {"update": [], "act": []}
for i in range(repeats + 2):
    for name, fn in (("update", lambda: agent.update(buf.sample(rng))), ("act", lambda: agent.act(obs, False, False))):
        start = time.perf_counter(); fn(); took = time.perf_counter() - start
        governor.tick()
        if i >= 2:
            out[name].append(took)
print(json.dumps({k: statistics.median(v) for k, v in out.items()}))
"""


def _busy(stop: mp.synchronize.Event) -> None:
    while not stop.is_set():
        sum(range(10_000))


def _child(policy: dict[str, str], threads: int, repeats: int) -> dict[str, float]:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")} | policy
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(threads), str(repeats)], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=15, help="timed calls of each after 2 warm-ups")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    results: dict[str, dict[str, dict[str, float]]] = {}
    for load in ("idle", "one core busy"):
        stop = mp.Event()
        busy = mp.Process(target=_busy, args=(stop,), daemon=True) if load != "idle" else None
        if busy is not None:
            busy.start()
            time.sleep(0.5)
        try:
            for name, policy in POLICIES.items():
                # threads=-1: flatwm's governor (flatwm.train.threads), under libgomp's default policy
                for threads in (1, 2, -1) if name == "gomp-default" else (1, 2):
                    key = f"{load} | {name} | threads={threads}"
                    results[key] = _child(policy, threads, args.repeats)
                    print(f"{key}: update {results[key]['update']:.3f} s, act {results[key]['act']:.3f} s", flush=True)
        finally:
            stop.set()
            if busy is not None:
                busy.join()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"load": os.getloadavg(), "cpus": os.cpu_count(), "medians_s": results}, indent=2) + "\n"
    )


if __name__ == "__main__":
    main()
