"""SAM at the paper's smallest radii beside the float noise of the same update (issue 28, item 3):
per comparison, the mean over seeds of |x / x0 - 1| for held-out quantities after the last update,
from the runs of spec-tiny-radii.yaml and spec-tiny-radii-noise.yaml.

    python docs/results/offline-mechanism/tiny_radii_noise.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

RUNS = Path(__file__).parent / "runs"
QUANTITIES = ("heldout_consistency", "heldout_latent_16", "heldout_lambda_max", "heldout_value_centred_mae")
# (rho, threads, cpu_kernels) of each side of a comparison
COMPARISONS = {
    "SAM at 1e-8 against radius 0": ((1e-8, 1, True), (0.0, 1, True)),
    "SAM at 5e-7 against radius 0": ((5e-7, 1, True), (0.0, 1, True)),
    "SAM at 5e-6 against radius 0": ((5e-6, 1, True), (0.0, 1, True)),
    "radius 0, two threads against one": ((0.0, 2, True), (0.0, 1, True)),
    "radius 0, two threads, the kernels off against on": ((0.0, 2, False), (0.0, 2, True)),
}


def load() -> dict[tuple[float, int, bool], dict[int, dict[str, float]]]:
    out: dict[tuple[float, int, bool], dict[int, dict[str, float]]] = {}
    for sweep in ("offline-tiny-radii", "offline-tiny-radii-noise"):
        for f in sorted((RUNS / sweep).rglob("final.json")):
            final, cfg = json.loads(f.read_text()), json.loads((f.parent / "config.json").read_text())
            key = (float(final["sam"]["rho"]), int(cfg["threads"]), bool(cfg.get("cpu_kernels", True)))
            out.setdefault(key, {})[int(final["seed"])] = {
                k: float(v) for k, v in final["last"].items() if v not in ("", None)
            }
    return out


def main() -> None:
    runs = load()
    print("| comparison | seeds | " + " | ".join(QUANTITIES) + " |")
    print("|---|---|" + "---|" * len(QUANTITIES))
    for name, (a, b) in COMPARISONS.items():
        seeds = sorted(set(runs.get(a, {})) & set(runs.get(b, {})))
        cells = [f"{100 * np.mean([abs(runs[a][s][q] / runs[b][s][q] - 1) for s in seeds]):.2f}%" for q in QUANTITIES]
        print(f"| {name} | {len(seeds)} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
