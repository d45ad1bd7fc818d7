"""What the online study's training runs cost, per task and arm, from the runs' own logs, beside the
plan made from the pilot (issue 29 budgets about 60 core-hours in all; each run uses one thread on
one core, so a run's wall time is its core time).

    python docs/results/online-cpu/cost.py RUNS/online-cpu
    python docs/results/online-cpu/cost.py docs/results/online-cpu/runs/online-cpu   # the committed files

Per run, the parts are :func:`pilot.pilot`'s (its docstring defines them): the whole run is the
``elapsed_time`` of its last ``train.csv`` row, which a resumed run carries over from its checkpoint
(the wall time it ran, not the time it waited between sessions). Runs not yet at their last step
are counted apart ("unfinished", their wall time so far).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path

from pilot import pilot, table_rows


def arm(config: dict) -> str:
    rho = float((config.get("sam") or {}).get("rho") or 0.0)
    return "radius 0" if rho == 0 else f"rho={rho:g}"


def costs(root: Path) -> tuple[dict[tuple[str, str], list[dict]], dict[tuple[str, str], list[float]]]:
    """(task, arm) -> the finished runs' costs; (task, arm) -> the unfinished runs' wall time so far."""
    done: dict[tuple[str, str], list[dict]] = defaultdict(list)
    going: dict[tuple[str, str], list[float]] = defaultdict(list)
    for path in sorted(root.rglob("train.csv")):
        run = path.parent
        config = json.loads((run / "config.json").read_text())
        rows = table_rows(path)
        if not rows:
            continue
        key = (config["task"], arm(config))
        if int(rows[-1]["step"]) >= int(config["steps"]):
            done[key].append(pilot(run, None))
        else:
            going[key].append(float(rows[-1]["elapsed_time"]))
    return done, going


def markdown(done: dict[tuple[str, str], list[dict]], going: dict[tuple[str, str], list[float]]) -> str:
    out = [
        "| task | arm | finished runs | whole run (median, range) | online step (median) | evaluation per episode "
        "(median) | core-hours |",
        "|---|---|---|---|---|---|---|",
    ]
    total = 0.0
    for key in sorted(set(done) | set(going)):
        runs = done.get(key, [])
        hours = sum(r["total_s"] for r in runs) / 3600
        total += hours
        if runs:
            whole = [r["total_s"] / 60 for r in runs]
            per = [r["eval_seconds"] / r["eval_episodes"] for r in runs if r["eval_episodes"]]
            cells = (
                f"{statistics.median(whole):.0f} min ({min(whole):.0f}-{max(whole):.0f}) | "
                f"{statistics.median(r['online_step_s'] for r in runs):.2f} s | "
                f"{statistics.median(per):.0f} s"
            )
        else:
            cells = "- | - | -"
        out.append(f"| {key[0]} | {key[1]} | {len(runs)} | {cells} | {hours:.1f} |")
    unfinished = [s for v in going.values() for s in v]
    out += [
        "",
        f"Finished runs: {sum(map(len, done.values()))}, {total:.1f} core-hours; unfinished: {len(unfinished)}, "
        f"{sum(unfinished) / 3600:.1f} core-hours so far.",
    ]
    return "\n".join(out) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path, help="the study's folder of runs (RUNS/online-cpu)")
    args = parser.parse_args()
    done, going = costs(args.runs)
    if not done and not going:
        print(f"{args.runs}: no run with a train.csv", file=sys.stderr)
        return 1
    print(markdown(done, going), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
