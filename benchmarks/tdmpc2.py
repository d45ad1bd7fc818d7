"""TD-MPC2 update and act() timings on dog-run and cartpole-swingup shapes (model size 5, batch 256),
SAM off / term / full, eager and (dog-run) with compile=true, written to ``benchmarks/results/tdmpc2.json``.

    python benchmarks/tdmpc2.py [--repeats 20] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flatwm.bench import bench_tdmpc2

RESULTS = Path(__file__).parent / "results" / "tdmpc2.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=20, help="timed rounds after 3 warm-ups")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--out", type=Path, default=RESULTS, help="where to write the JSON results")
    args = parser.parse_args()
    runs = {"dmc/dog-run": ("dmc/dog-run", False), "dmc/cartpole-swingup": ("dmc/cartpole-swingup", False)}
    runs["dmc/dog-run compile=true"] = ("dmc/dog-run", True)
    results = {
        name: bench_tdmpc2(
            task=task, model_size=5, batch_size=256, repeats=args.repeats, threads=args.threads, compile=c
        )
        for name, (task, c) in runs.items()
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    for task, r in results.items():
        t = r["timings"]
        print(
            f"{task}: update off {t['update_off']['median_s']:.3f} s, term {t['update_term']['median_s']:.3f} s "
            f"({r['term_over_off']:.2f}x), full {t['update_full']['median_s']:.3f} s ({r['full_over_off']:.2f}x); "
            f"act {t['act']['median_s']:.3f} s"
        )


if __name__ == "__main__":
    main()
