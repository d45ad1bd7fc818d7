"""TWISTER update and act() timings (presets tiny and paper; SAM off, on the world model, on the
TSSM alone), written to ``benchmarks/results/twister.json`` beside the side-by-side measurement of
the authors' code kept in ``benchmarks/results/twister_official_reference.json``.

    python benchmarks/twister.py [--repeats 5] [--threads 2] [--presets tiny,paper]

The reference was measured in one process, interleaved with flatwm's paper preset on the same
batches, by a local harness around the official ``nnet.models.TWISTER`` (its code is not part of
flatwm); see that file's fields for what was stubbed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flatwm.bench import bench_twister

RESULTS = Path(__file__).parent / "results"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds after one warm-up")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--presets", default="tiny,paper", help="comma-separated presets")
    parser.add_argument("--out", type=Path, default=RESULTS / "twister.json", help="where to write the JSON results")
    args = parser.parse_args()
    result = {
        "flatwm": bench_twister(presets=tuple(args.presets.split(",")), repeats=args.repeats, threads=args.threads)
    }
    reference = RESULTS / "twister_official_reference.json"
    if reference.exists():
        result["official_side_by_side"] = json.loads(reference.read_text())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    for preset, r in result["flatwm"]["presets"].items():
        t, p = r["timings"], r["parts_median_s"]
        print(
            f"{preset}: update off {t['update_off']['median_s']:.3f} s (world model {p['off']['world_model']:.3f} s), "
            f"SAM world model {t['update_sam_world_model']['median_s']:.3f} s ({r['sam_world_model_over_off']:.2f}x), "
            f"SAM TSSM {t['update_sam_dynamics']['median_s']:.3f} s ({r['sam_dynamics_over_off']:.2f}x); "
            f"act {t['act']['median_s'] * 1000:.1f} ms"
        )
    if "official_side_by_side" in result:
        med = result["official_side_by_side"]["median_s"]
        print(
            f"official (side by side): update {med['official']['update']:.2f} s; flatwm {med['flatwm_off']['update']:.2f} s"
        )


if __name__ == "__main__":
    main()
