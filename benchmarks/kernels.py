"""flatwm's fused CPU blocks per element, beside the eager blocks and plain passes, in one process.

Times ``ln_act_forward`` and forward + ``ln_act_backward`` (LayerNorm -> Mish and LayerNorm ->
SimNorm over groups of 8) called directly, on a (rows x cols) float32 tensor, one thread, interleaved with:
the eager definitions of the same blocks (``F.layer_norm`` then flatwm's Mish or SimNorm, forward
and forward + backward), and a copy and a ``torch.tanh`` of the same tensor (what a pass costs
here). With ``--against OLD.c`` an earlier ``cpu_kernels.c`` is built with the same compiler and
flags and timed in the same rounds, for a like-for-like A/B of a kernel change.

    python benchmarks/kernels.py [--rows 536 --cols 384] [--against /path/old/cpu_kernels.c]
        [--repeats 300] [--out benchmarks/results/kernels.json]

The default shape is a size-1 plan's hidden layer (512 samples + 24 policy trajectories, mlp_dim 384).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from flatwm.bench import _machine, time_interleaved
from flatwm.nn import cpu_kernels
from flatwm.nn.layers import mish, simnorm

EPS = 1e-5


class Buffers:
    """The tensors the kernels read and write, shared by every library timed: how a buffer lies
    against another in memory (4 KiB apart, say) moves a kernel's time by up to ~10% here, so an
    A/B must not give each side buffers of its own."""

    def __init__(self, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> None:
        rows, cols = x.shape
        self.x, self.w, self.b, self.c = x, w, b, torch.zeros(cols)
        self.y, self.gx, self.gy = torch.empty_like(x), torch.empty_like(x), torch.randn_like(x)
        self.mean, self.rstd = torch.empty(rows), torch.empty(rows)
        self.gw, self.gb, self.gc = (torch.empty(cols) for _ in range(3))


def kernel_cases(lib: ctypes.CDLL, name: str, t: Buffers) -> dict[str, Callable[[], Any]]:
    rows, cols = t.x.shape
    forward_args = [u.data_ptr() for u in (t.x, t.c, t.w, t.b, t.y, t.mean, t.rstd)]
    backward_args = [u.data_ptr() for u in (t.gy, t.y, t.x, t.c, t.mean, t.rstd, t.w, t.b, t.gx, t.gw, t.gb, t.gc)]
    cases: dict[str, Callable[[], Any]] = {}
    for act, dim in (("mish", 0), ("simnorm", 8)):

        def forward(dim: int = dim) -> None:
            lib.ln_act_forward(*forward_args, rows, cols, dim, EPS)

        def backward(dim: int = dim) -> None:
            forward(dim)  # its own saved statistics and SimNorm's output, whatever ran before
            lib.ln_act_backward(*backward_args, rows, cols, dim)

        cases[f"{name}_{act}_forward"] = forward
        cases[f"{name}_{act}_forward_backward"] = backward
    return cases


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", type=int, default=536)
    parser.add_argument("--cols", type=int, default=384)
    parser.add_argument("--against", type=Path, help="an earlier cpu_kernels.c, built and timed beside")
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/kernels.json"))
    args = parser.parse_args()
    if args.rows < 1 or args.cols < 8 or args.cols % 8:
        parser.error(
            f"--rows must be >= 1 and --cols a multiple of 8 (SimNorm's groups), got {args.rows} x {args.cols}"
        )
    if args.against is not None and not args.against.is_file():
        parser.error(f"--against {args.against}: no such file (give the path of an earlier cpu_kernels.c)")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    x = torch.randn(args.rows, args.cols) * 2
    w, b = torch.rand(args.cols) + 0.5, torch.randn(args.cols) * 0.1
    lib = cpu_kernels.library()
    if lib is None:
        print("flatwm's fused CPU kernel is unavailable here (no C compiler, or FLATWM_CPU_KERNELS=0)", file=sys.stderr)
        return 1
    buffers = Buffers(x, w, b)
    cases = kernel_cases(lib, "flatwm", buffers)
    if args.against is not None:
        cases.update(kernel_cases(cpu_kernels.compiled(args.against), "against", buffers))
    xg, wg, bg = (t.clone().requires_grad_() for t in (x, w, b))
    gy = torch.randn_like(x)

    def eager(act: str) -> torch.Tensor:
        h = F.layer_norm(xg, (args.cols,), wg, bg, EPS)
        return mish(h) if act == "mish" else simnorm(h, 8)

    for act in ("mish", "simnorm"):
        cases[f"eager_{act}_forward"] = lambda act=act: eager(act).detach()
        cases[f"eager_{act}_forward_backward"] = lambda act=act: torch.autograd.grad(eager(act), (xg, wg, bg), gy)
    cases["copy"] = lambda: x.clone()
    cases["tanh"] = lambda: torch.tanh(x)
    timed = time_interleaved(cases, args.repeats, warmup=10)
    n = args.rows * args.cols
    per_element = {k: v["median_s"] / n * 1e9 for k, v in timed.items()}
    result = {
        "benchmark": "kernels",
        **_machine(torch.device("cpu")),
        "rows": args.rows,
        "cols": args.cols,
        "against": str(args.against) if args.against else None,
        "repeats": args.repeats,
        "ns_per_element": per_element,
        "timings": timed,
    }
    if args.against is not None:
        result["against_over_flatwm"] = {
            k.removeprefix("flatwm_"): timed[k.replace("flatwm_", "against_", 1)]["median_s"] / v["median_s"]
            for k, v in timed.items()
            if k.startswith("flatwm_")
        }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    width = max(map(len, per_element))
    for k, v in per_element.items():
        print(f"{k:{width}s}  {v:6.3f} ns/element  ({timed[k]['median_s'] * 1e6:8.1f} us)")
    for k, v in result.get("against_over_flatwm", {}).items():
        print(f"against / flatwm, {k}: {v:.3f}x")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
