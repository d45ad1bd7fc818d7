"""TD-MPC2 update and act() timings, SAM off / term / full, and where the time goes, written to
``benchmarks/results/tdmpc2.json``: model size 1 on one thread and model size 5 on two, each on
cartpole-swingup and dog-run shapes (batch 256).

    python benchmarks/tdmpc2.py [--repeats 20]
    python benchmarks/tdmpc2.py --case dmc/walker-run,1,1,64 --out benchmarks/results/tdmpc2_offline_shapes.json

``--case task,size,threads,batch`` (repeatable) replaces the default cases: the second line measures
the offline study's shapes, whose SAM cost ratio ``flatwm report --offline`` uses for equal compute.

Per case the profiler's shares (matrix products, elementwise, other ops, outside ops), the ratio of
the median time to the matrix-product FLOP floor at this machine's measured matmul rate, the
number of ops it issues from Python and its ratio to that floor plus their dispatch cost (the
least eager execution of that op sequence takes, measured in the same run), peak tensor memory,
and SAM's extra time split into its ascent gradient, re-evaluation and the rest.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flatwm.bench import bench_tdmpc2

RESULTS = Path(__file__).parent / "results" / "tdmpc2.json"
CASES = [
    (task, size, threads, 256) for size, threads in ((1, 1), (5, 2)) for task in ("dmc/cartpole-swingup", "dmc/dog-run")
]


def parse_case(text: str) -> tuple[str, int, int, int]:
    try:
        task, size, threads, batch = text.split(",")
        return task, int(size), int(threads), int(batch)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--case {text!r}: expected task,size,threads,batch") from None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=20, help="timed rounds after 3 warm-ups")
    parser.add_argument("--out", type=Path, default=RESULTS, help="where to write the JSON results")
    parser.add_argument("--case", type=parse_case, action="append", help="task,size,threads,batch (repeatable)")
    args = parser.parse_args()
    results = {}
    for task, size, threads, batch in args.case or CASES:
        name = f"{task} size={size} threads={threads}" + (f" batch={batch}" if batch != 256 else "")
        r = results[name] = bench_tdmpc2(
            task=task, model_size=size, batch_size=batch, repeats=args.repeats, threads=threads
        )
        t, p = r["timings"], r["profiles"]
        print(
            f"{name}: update off {t['update_off']['median_s']:.3f} s, term {t['update_term']['median_s']:.3f} s "
            f"({r['term_over_off']:.2f}x; FLOP ratio {p['sam_term_extra']['matmul_gflop_ratio']:.3f}), "
            f"full {t['update_full']['median_s']:.3f} s ({r['full_over_off']:.2f}x); act {t['act']['median_s']:.3f} s"
        )
        for case in ("update_off", "act"):
            s = p[case]["shares"]
            print(
                f"  {case}: matmul {s['matmul']:.0%}, elementwise {s['elementwise']:.0%}, other ops {s['other_ops']:.0%}, "
                f"outside ops {s['outside_ops']:.0%}; {p[case]['over_floor']:.1f}x the FLOP floor; "
                f"{p[case]['ops_issued']:.0f} ops issued, {p[case]['over_eager_floor']:.1f}x the FLOP floor + their "
                f"dispatch ({p['op_overhead_s'] * 1e6:.1f} us an op); peak {p[case]['peak_mib']:.0f} MiB"
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
