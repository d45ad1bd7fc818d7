"""The fused CPU kernels behind TD-MPC2's LayerNorm -> Mish and LayerNorm -> SimNorm blocks, and
how they are built.

Eager PyTorch evaluates LayerNorm -> Mish as about seven passes over the activations (the
layer norm, then the one-exponential Mish of :mod:`flatwm.nn.layers`), and the backward as about
six: at model size 1 they cost more than the matrix products around them. LayerNorm -> SimNorm
adds a strided softmax and its copies. ``cpu_kernels.c`` does each block, each direction, in one
pass per row, vectorised by the compiler (Mish's divisions in a second sweep over each 64-element
chunk of the row while it is in L1: see the C file for why). The forward keeps each row's mean
and 1 / std, and the backward recomputes the normalised rows from the block's input: no
normalised copy is stored.

They are an option, never a requirement. The C file is compiled on first use with the system's C
compiler (``$CC`` or ``cc``) into ``$FLATWM_CACHE`` (default ``~/.cache/flatwm``), keyed by the
source, the flags and the CPU, in under a second. Where no compiler works, or with
``FLATWM_CPU_KERNELS=0``, the eager formulation runs instead, with one warning. It is used for
contiguous float32 tensors on the CPU; float64 (the official-code oracles) and other devices keep
the eager path. Values and gradients equal the float64 definitions to float32 rounding
(``tests/unit/test_cpu_kernels.py``). Second derivatives (Hessian-vector products) recompute the
block eagerly and differentiate that, so they are exact too.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

_SOURCE = Path(__file__).with_name("cpu_kernels.c")
_FLAGS = ["-O3", "-march=native", "-fopenmp-simd", "-fno-math-errno", "-fno-trapping-math", "-shared", "-fPIC"]
_P = ctypes.c_void_p
_I = ctypes.c_int64

# the profiler's names for the calls, forward and backward of each block (flatwm.bench counts
# them as elementwise work)
EVENTS = {act: (f"flatwm::layer_norm_{act}", f"flatwm::layer_norm_{act}_backward") for act in ("mish", "simnorm")}

_lib: ctypes.CDLL | None = None
_tried = False


def _cpuinfo() -> str | None:
    """/proc/cpuinfo's text, or None where there is none."""
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return None


def _cpu_signature() -> str:
    """The CPU's model and feature flags: a library built with -march=native runs only where they match."""
    text = _cpuinfo()
    if text is None:
        return platform.processor() or platform.machine()
    keep = [line for line in text.splitlines() if line.startswith(("model name", "flags"))][:2]
    return "\n".join(keep) or platform.machine()


def cpu_model(cpuinfo: str | None = None) -> str:
    """The CPU's model name and widest vector extension the fused kernels can use, e.g.
    ``"AMD EPYC (x86_64, avx2)"``: runs record it because float rounding, and so a run's digits,
    depend on the vector width the kernels were built for. ``cpuinfo`` is /proc/cpuinfo's text
    (read when not given)."""
    if cpuinfo is None:
        cpuinfo = _cpuinfo() or ""
    fields = dict(line.split(":", 1) for line in cpuinfo.splitlines()[:64] if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    name = fields.get("model name") or platform.processor() or "unknown CPU"
    flags = set(fields.get("flags", "").split())
    widest = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), None)
    return f"{name} ({platform.machine()}{', ' + widest if widest else ''})"


def _torch_uses_libgomp() -> bool:
    """True where torch's threads come from a GNU OpenMP runtime already loaded in this process.

    The kernel is then built with ``-fopenmp``: its ``libgomp.so.1`` resolves to that same
    runtime, so it splits rows over torch's own threads (and follows ``torch.set_num_threads``)
    rather than starting a second pool that would fight torch's for the cores."""
    if "parallel backend: OpenMP" not in torch.__config__.parallel_info():
        return False
    try:
        return "libgomp" in Path("/proc/self/maps").read_text()
    except OSError:
        return False


def _flags() -> list[str]:
    flags = list(_FLAGS)
    if platform.machine().lower() in ("x86_64", "amd64"):
        # where the CPU has AVX-512, full-width vectors: measured here, the forward 1.6x and the
        # backward 1.45x faster than the compiler's default of 256-bit ones
        flags.append("-mprefer-vector-width=512")
    if _torch_uses_libgomp():
        flags.append("-fopenmp")
    return flags


def _build(path: Path = _SOURCE) -> Path:
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        raise RuntimeError("no C compiler found (set CC, or install cc / gcc)")
    source = path.read_bytes()
    flags = _flags()
    key = hashlib.sha256(source + " ".join([compiler, *flags, _cpu_signature()]).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("FLATWM_CACHE", Path.home() / ".cache" / "flatwm")) / "kernels"
    target = cache / f"cpu_kernels-{key}.so"
    if target.exists():
        return target
    cache.mkdir(parents=True, exist_ok=True)
    # compile to a private name, then rename: sweep workers may build at the same moment
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        built = Path(tmp) / target.name
        result = subprocess.run(
            [compiler, *flags, str(path), "-o", str(built), "-lm"], capture_output=True, text=True, check=False
        )
        if result.returncode != 0:
            raise RuntimeError(f"{compiler} failed on {path.name}: {result.stderr.strip()[-2000:]}")
        os.replace(built, target)
    return target


def library() -> ctypes.CDLL | None:
    """The compiled kernels, built on the first call; None when disabled or when building failed."""
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    if os.environ.get("FLATWM_CPU_KERNELS", "1") == "0":
        return None
    try:
        _lib = compiled()
    except (OSError, RuntimeError, subprocess.SubprocessError) as err:
        warnings.warn(f"flatwm's fused CPU kernel is unavailable, using the eager path: {err}", stacklevel=2)
        return None
    return _lib


def compiled(source: Path = _SOURCE) -> ctypes.CDLL:
    """The kernels of ``source`` (flatwm's, or an earlier version of the file for a benchmark),
    built with the same compiler and flags (cached) and loaded."""
    lib = ctypes.CDLL(str(_build(source)))
    lib.ln_act_forward.argtypes = [_P] * 7 + [_I, _I, _I, ctypes.c_float]
    lib.ln_act_forward.restype = None
    lib.ln_act_backward.argtypes = [_P] * 12 + [_I, _I, _I]
    lib.ln_act_backward.restype = ctypes.c_int
    return lib


def _labelled(name: str) -> contextlib.AbstractContextManager[Any]:
    """The call named in the profiler's record when one is recording; nothing otherwise (entering
    a record_function costs more than a small kernel)."""
    return torch.profiler.record_function(name) if torch.autograd._profiler_enabled() else contextlib.nullcontext()


def _ptr(t: Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def _forward(
    lib: ctypes.CDLL, x: Tensor, c: Tensor, w: Tensor, b: Tensor, eps: float, dim: int | None, save: bool
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    cols = x.shape[-1]
    rows = x.numel() // cols
    c, w, b = c.contiguous(), w.contiguous(), b.contiguous()
    y = torch.empty_like(x)
    mean = x.new_empty(rows) if save else None
    rstd = x.new_empty(rows) if save else None
    with _labelled(EVENTS["mish" if dim is None else "simnorm"][0]):
        lib.ln_act_forward(*map(_ptr, (x, c, w, b, y, mean, rstd)), rows, cols, dim or 0, eps)
    return y, mean, rstd


def eager_layer_norm_act(
    x: Tensor, w: Tensor, b: Tensor, eps: float, simnorm_dim: int | None = None, bias: Tensor | None = None
) -> Tensor:
    """The block by its definition: act(LayerNorm(x + bias; w, b, eps)), act Mish, or SimNorm
    over groups of ``simnorm_dim`` when that is given."""
    from flatwm.nn.layers import mish, simnorm

    h = F.layer_norm(x if bias is None else x + bias, (x.shape[-1],), w, b, eps)
    return mish(h) if simnorm_dim is None else simnorm(h, simnorm_dim)


class _LayerNormAct(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: Tensor, c: Tensor, w: Tensor, b: Tensor, eps: float, dim: int | None) -> Tensor:
        lib = library()
        assert lib is not None
        y, mean, rstd = _forward(lib, x, c, w, b, eps, dim, save=True)
        # SimNorm's backward is computed from its output, Mish's from its input alone
        ctx.save_for_backward(x, c, w, b, mean, rstd, *(() if dim is None else (y,)))
        ctx.eps, ctx.dim = eps, dim
        return y

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        x, c, w, b, mean, rstd, *out = ctx.saved_tensors
        dim = ctx.dim
        if torch.is_grad_enabled():
            # double backward: differentiate the eager block, built on the saved inputs so that the
            # gradients returned stay functions of them
            inputs = [t if t.requires_grad else t.detach().requires_grad_() for t in (x, c, w, b)]
            y = eager_layer_norm_act(inputs[0], inputs[2], inputs[3], ctx.eps, dim, inputs[1])
            grads = torch.autograd.grad(y, inputs, grad, create_graph=True)
            return *(g if need else None for g, need in zip(grads, ctx.needs_input_grad[:4])), None, None
        lib = library()
        assert lib is not None
        cols = x.shape[-1]
        rows = x.numel() // cols
        grad, c, w = grad.contiguous(), c.contiguous(), w.contiguous()
        gx = torch.empty_like(x)
        gc, gw, gb = (torch.empty(cols, dtype=x.dtype) for _ in range(3))
        y = out[0] if out else None
        with _labelled(EVENTS["mish" if dim is None else "simnorm"][1]):
            failed = lib.ln_act_backward(
                *map(_ptr, (grad, y, x, c, mean, rstd, w, b.contiguous(), gx, gw, gb, gc)), rows, cols, dim or 0
            )
        if failed:
            raise MemoryError(f"the fused LayerNorm block's backward could not allocate {5 * cols} floats per thread")
        return gx, gc, gw, gb, None, None


_zeros: dict[int, Tensor] = {}


def layer_norm_act(x: Tensor, w: Tensor, b: Tensor, eps: float, simnorm_dim: int | None = None) -> Tensor:
    """act(LayerNorm(x; w, b, eps)) over the last axis, act Mish or SimNorm over groups of
    ``simnorm_dim``: fused on the CPU in float32, eager otherwise."""
    if not (fusable(x, w, b) and x.is_contiguous() and x.numel()):
        return eager_layer_norm_act(x, w, b, eps, simnorm_dim)
    return _fused(x, None, w, b, eps, simnorm_dim)


def linear_layer_norm_act(
    x: Tensor, weight: Tensor, bias: Tensor, w: Tensor, b: Tensor, eps: float, simnorm_dim: int | None = None
) -> Tensor:
    """act(LayerNorm(Linear(x; weight, bias); w, b, eps)), TD-MPC2's blocks without dropout:
    where the block is fused, the bias is added in its pass instead of in one of its own."""
    if fusable(x, weight, bias, w, b):
        h = F.linear(x, weight)  # contiguous
        if h.numel() and h.dtype is torch.float32:  # not under CPU autocast to a lower precision
            return _fused(h, bias, w, b, eps, simnorm_dim)
    return eager_layer_norm_act(F.linear(x, weight, bias), w, b, eps, simnorm_dim)


def _fused(x: Tensor, bias: Tensor | None, w: Tensor, b: Tensor, eps: float, dim: int | None) -> Tensor:
    c = bias if bias is not None else _zeros.setdefault(x.shape[-1], torch.zeros(x.shape[-1], dtype=torch.float32))
    if torch.is_grad_enabled() and (x.requires_grad or w.requires_grad or b.requires_grad or c.requires_grad):
        return _LayerNormAct.apply(x, c, w, b, eps, dim)
    assert _lib is not None
    return _forward(_lib, x, c, w, b, eps, dim, save=False)[0]


def fusable(*tensors: Tensor) -> bool:
    """Whether the fused kernel takes these tensors: float32 on the CPU, a kernel built, and not
    under torch.compile (which fuses the eager block itself; a foreign call would break its graph)."""
    for t in tensors:  # a loop, not all(<generator>): this runs for every layer of every plan
        if t.dtype is not torch.float32 or t.device.type != "cpu":
            return False
    return not torch.compiler.is_compiling() and library() is not None
