"""The pilot's table: per task, the random policy's return, the learning curve and the final return
against it (the study keeps tasks whose final return is at least 3x the random policy's), and what
each part of a run cost in wall time, to plan the study from.

    python docs/results/online-cpu/pilot.py RUNS/online-cpu --random RUNS/random-policy \
        --save-random docs/results/online-cpu/random-policy.csv > docs/results/online-cpu/pilot.md
    python docs/results/online-cpu/pilot.py docs/results/online-cpu/runs/online-cpu \
        --random docs/results/online-cpu/random-policy.csv          # the same table from the committed files

Costs, from the run's own logs (``train.csv`` per episode, ``eval.csv`` per evaluation; each row's
``elapsed_time`` is the run's wall time when it was written, evaluations included):
- evaluation: the sum of ``eval_seconds``, and per episode;
- seeding: ``elapsed_time`` at the last episode of random actions (``seed_steps``), less the
  evaluations before it;
- pretraining: the episode that holds the burst of ``seed_steps`` updates, less the evaluations in
  it and less one online episode (at the online rate below);
- an online step (act, physics, one update): the wall time from the end of the pretraining episode
  to the end of the run, less the evaluations in it, per step.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
from pathlib import Path

import torch


def table_rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def random_returns(source: Path, task: str) -> list[float]:
    """The random policy's episode returns on ``task``: from ``flatwm collect``'s data_dir (its
    ``<task>/random.pt``), or from a CSV of task, episode, return (``--save-random``'s)."""
    if source.suffix == ".csv":
        return [float(r["return"]) for r in table_rows(source) if r["task"] == task]
    dataset = torch.load(source / task.replace("/", "-") / "random.pt", weights_only=False)
    return [float(e["reward"][1:].sum()) for e in dataset["episodes"]]


def pilot(run: Path, random_root: Path) -> dict:
    cfg = json.loads((run / "config.json").read_text())
    evals, train = table_rows(run / "eval.csv"), table_rows(run / "train.csv")
    steps = int(cfg["steps"])
    at = {int(r["step"]): float(r["elapsed_time"]) for r in train}
    length = min(at)  # the first episode's end: the episode length in steps
    # seed_steps -1 is the official default, max(1000, 5 episodes) (flatwm.train.loop.seed_steps)
    seed_steps = int(cfg["seed_steps"]) if int(cfg["seed_steps"]) >= 0 else max(1000, 5 * length)

    def evaluating(lo: int, hi: int) -> float:  # evaluations at steps in (lo, hi]
        return sum(float(r["eval_seconds"]) for r in evals if lo < int(r["step"]) <= hi)

    boundary = max(s for s in at if s <= seed_steps)  # the last episode of random actions
    burst = min(s for s in at if s > seed_steps)  # the episode that holds the pretraining burst
    online = (at[max(at)] - at[burst] - evaluating(burst, max(at))) / (max(at) - burst)
    seeding = at[boundary] - evaluating(0, boundary)
    pretraining = at[burst] - at[boundary] - evaluating(boundary, burst) - length * online
    random = random_returns(random_root, cfg["task"]) if random_root else []
    final = float(evals[-1]["episode_reward"])
    return {
        "task": cfg["task"],
        "steps": steps,
        "curve": [(int(r["step"]), int(r.get("episodes") or 0), float(r["episode_reward"])) for r in evals],
        "final": final,
        "random": statistics.fmean(random) if random else float("nan"),
        "random_sd": statistics.stdev(random) if len(random) > 1 else float("nan"),
        "random_episodes": len(random),
        "eval_seconds": sum(float(r["eval_seconds"]) for r in evals),
        "eval_episodes": sum(int(r.get("episodes") or 0) for r in evals),
        "seeding_s": seeding,
        "pretraining_s": pretraining,
        "online_step_s": online,
        "total_s": at[max(at)],
        "revision": json.loads((run / "meta.json").read_text()).get("git_revision", "")[:7],
    }


def markdown(rows: list[dict]) -> str:
    out = [
        "| task | random policy (mean ± sd, episodes) | evaluations (step: return, episodes) | final | final / random | kept (>= 3x) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        curve = "; ".join(f"{s}: {ret:.1f} ({n})" for s, n, ret in r["curve"])
        ratio = r["final"] / r["random"] if r["random"] > 0 else float("inf")
        out.append(
            f"| {r['task']} | {r['random']:.1f} ± {r['random_sd']:.1f} ({r['random_episodes']}) | {curve} | "
            f"{r['final']:.1f} | {ratio:.1f} | {'yes' if ratio >= 3 else 'no'} |"
        )
    out += [
        "",
        "| task | whole run | seeding | pretraining burst | online step | evaluation (per episode) | revision |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        per = r["eval_seconds"] / r["eval_episodes"] if r["eval_episodes"] else float("nan")
        out.append(
            f"| {r['task']} | {r['total_s'] / 60:.0f} min | {r['seeding_s']:.1f} s | "
            f"{r['pretraining_s'] / 60:.1f} min | {r['online_step_s']:.2f} s | {r['eval_seconds'] / 60:.1f} min "
            f"({per:.0f} s) | {r['revision']} |"
        )
    return "\n".join(out) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path, help="the pilot sweep's folder (RUNS/online-cpu)")
    parser.add_argument(
        "--random",
        type=Path,
        help="flatwm collect's data_dir of the random policy's episodes, or a CSV of their returns",
    )
    parser.add_argument("--save-random", type=Path, help="write the random policy's returns to this CSV too")
    args = parser.parse_args()
    runs = sorted(p.parent for p in args.runs.rglob("eval.csv") if (p.parent / "train.csv").exists())
    configs = {r: json.loads((r / "config.json").read_text()) for r in runs}
    complete = [
        r for r in runs if configs[r]["sam"]["rho"] == 0 and configs[r]["seed"] == 1
    ]  # the study's seed-1 radius-0 runs
    if not complete:
        print(f"{args.runs}: no radius-0 run with eval.csv and train.csv", file=sys.stderr)
        return 1
    rows = [pilot(r, args.random) for r in complete]
    if args.save_random and args.random:
        with args.save_random.open("w", newline="") as f:
            out = csv.writer(f, lineterminator="\n")
            out.writerow(["task", "episode", "return"])
            for task in sorted({r["task"] for r in rows}):
                out.writerows([task, i, repr(g)] for i, g in enumerate(random_returns(args.random, task)))
    print(markdown(rows), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
