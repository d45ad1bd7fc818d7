"""Speed of the agents on CPU (or any device): time per update and per act().

TWISTER (:func:`bench_twister`): per preset, SAM off, on the world model and on the TSSM alone,
from one initialisation, interleaved; each update is also split into its world-model and
actor-critic parts. The replay holds random frames of the game's shapes (speed does not depend
on the pixels).

TD-MPC2 (:func:`bench_tdmpc2`):

Three agents from one initialisation — SAM off, ``sam.mode=term`` and ``sam.mode=full``, SAM on
the dynamics — are timed interleaved in one process (the machine is shared and noisy): medians
over ``repeats`` rounds after ``warmup`` rounds. Updates sample from a replay buffer filled with
random episodes of the task's shapes, as training would; act() plans with MPPI at the official
settings. Shapes come from the real environment when its suite is installed, else from the
built-in table (dog-run: obs 223, action 38; cartpole-swingup: obs 5, action 1).
"""

from __future__ import annotations

import copy
import math
import platform
import random
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

import flatwm
from flatwm.agents.tdmpc2 import TDMPC2Agent, TDMPC2Config
from flatwm.buffers import EpisodeBuffer
from flatwm.config import build
from flatwm.nn import cpu_kernels
from flatwm.train.allocator import keep_freed_memory
from flatwm.train.run import resolve_device

SHAPES = {"dmc/dog-run": (223, 38), "dmc/cartpole-swingup": (5, 1)}
EPISODE = 500


def _shapes(task: str) -> tuple[int, int]:
    try:
        from flatwm.envs import make

        env = make(task, 0)
        dims = env.obs_dim, env.action_dim
        env.close()
        return dims
    except ImportError:
        if task not in SHAPES:
            raise
        return SHAPES[task]


def _filled_buffer(obs_dim: int, act_dim: int, cfg: TDMPC2Config, episodes: int = 4) -> EpisodeBuffer:
    g = torch.Generator().manual_seed(0)
    buf = EpisodeBuffer(10 * (EPISODE + 1) * episodes, cfg.horizon, cfg.batch_size)
    for _ in range(episodes):
        buf.add(
            {
                "obs": torch.randn(EPISODE + 1, obs_dim, generator=g),
                "action": torch.rand(EPISODE + 1, act_dim, generator=g) * 2 - 1,
                "reward": torch.rand(EPISODE + 1, generator=g),
                "terminated": torch.zeros(EPISODE + 1),
            }
        )
    return buf


def _prepare(threads: int, device: str) -> torch.device:
    """Threads, and on CPU the allocator setting training uses; the device to time on."""
    dev = resolve_device(device)  # first: a bad name is refused before anything is changed
    if threads > 0:
        torch.set_num_threads(threads)
    if dev.type == "cpu":
        keep_freed_memory()
    return dev


def _machine(dev: torch.device) -> dict[str, Any]:
    return {
        "flatwm": flatwm.__version__,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu": cpu_kernels.cpu_model(),
        "device": str(dev),
        "threads": torch.get_num_threads(),
        "fused_cpu_kernel": dev.type == "cpu" and cpu_kernels.library() is not None,
    }


def time_interleaved(cases: dict[str, Callable[[], Any]], repeats: int, warmup: int = 3) -> dict[str, dict[str, float]]:
    """Run every case once per round, ``warmup`` rounds untimed then ``repeats`` timed; per case
    the median, min and max seconds. Each round runs the cases in a new order (seeded), so that no
    case always follows the same one: what a case leaves in the caches speeds or slows the next
    (measured here: a kernel ran 10% slower after a case that streams a fresh tensor)."""
    times: dict[str, list[float]] = {name: [] for name in cases}
    names, order = list(cases), random.Random(0)
    for i in range(warmup + repeats):
        order.shuffle(names)
        for name in names:
            fn = cases[name]
            start = time.perf_counter()
            fn()
            if i >= warmup:
                times[name].append(time.perf_counter() - start)
    return {
        name: {"median_s": statistics.median(t), "min_s": min(t), "max_s": max(t), "n": len(t)}
        for name, t in times.items()
    }


# Where time goes, by the self time of the profiler's ops. Matrix products: what the FLOP floor
# counts. Elementwise: pointwise arithmetic, activations, normalisations, softmaxes and their
# backward passes, dropout masks. Everything else (copies, reductions, indexing, the optimizer's
# foreach kernels) is "other ops"; wall time outside any op (Python, dispatch) is "outside ops".
MATMUL_OPS = frozenset(
    {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::addmv", "aten::mv", "aten::dot"}
)
ELEMENTWISE_OPS = frozenset(
    "aten::" + name
    for name in (
        "mish mish_backward tanh tanh_backward sigmoid sigmoid_backward exp exp_ expm1 log log1p log_ sign abs "
        "sqrt rsqrt reciprocal reciprocal_ neg pow square add add_ sub sub_ rsub mul mul_ div div_ addcmul "
        "addcmul_ addcdiv addcdiv_ lerp lerp_ clamp clamp_ clamp_min clamp_max maximum minimum where "
        "nan_to_num masked_fill masked_fill_ relu threshold_backward silu silu_backward gelu gelu_backward "
        "native_layer_norm native_layer_norm_backward _softmax _softmax_backward_data _log_softmax "
        "_log_softmax_backward_data bernoulli_ native_dropout native_dropout_backward fill_ zero_ "
        "le gt lt ge eq ne logical_and floor frac mse_loss mse_loss_backward binary_cross_entropy_with_logits"
    ).split()
) | {name for pair in cpu_kernels.EVENTS.values() for name in pair}


def matmul_peak_gflops(device: torch.device, size: int = 1024, repeats: int = 5) -> float:
    """This machine's dense float32 matrix-product rate at the current thread count: the best of
    ``repeats`` timed loops of size x size products (about 2 GFLOP a loop, one product at 1024),
    after one untimed loop. The rate the FLOP floor of a case is computed at."""
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    calls = max(1, 2**31 // (2 * size**3))
    best = math.inf
    for i in range(repeats + 1):
        _sync(device)
        start = time.perf_counter()
        for _ in range(calls):
            a @ b
        _sync(device)
        if i > 0:
            best = min(best, (time.perf_counter() - start) / calls)
    return 2 * size**3 / best / 1e9


def op_overhead_s(repeats: int = 20, calls: int = 1000) -> float:
    """The median cost of one eager op too small to compute anything (an 8-element multiply):
    Python binding and dispatch, what every op a case issues from Python pays at least."""
    a, b = torch.randn(8), torch.randn(8)

    def ops() -> None:
        for _ in range(calls):
            torch.mul(a, b)

    return time_interleaved({"ops": ops}, repeats, warmup=1)["ops"]["median_s"] / calls


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def profile_case(fn: Callable[[], Any], device: torch.device, peak_gflops: float, calls: int = 3) -> dict[str, Any]:
    """One case under the profiler: the shares of its wall time (matrix products, elementwise,
    other ops, outside ops), its matrix-product GFLOP, the FLOP floor at ``peak_gflops``, the
    heaviest ops, SAM's labelled parts, and the peak memory its tensors held above the start."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        start_mem = torch.cuda.memory_allocated(device)
    with profile(activities=activities, with_flops=True, profile_memory=device.type == "cpu") as prof:
        _sync(device)
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        _sync(device)
        wall = (time.perf_counter() - start) / calls
    events = [e for e in prof.events() if e.device_type == torch.autograd.DeviceType.CPU]
    self_us: dict[str, float] = {}
    for e in events:
        self_us[e.name] = self_us.get(e.name, 0.0) + e.self_cpu_time_total
    parts = {"matmul": 0.0, "elementwise": 0.0, "other_ops": 0.0}
    for name, us in self_us.items():
        if name.startswith(("sam/", "[memory]")):
            continue
        parts["matmul" if name in MATMUL_OPS else "elementwise" if name in ELEMENTWISE_OPS else "other_ops"] += us
    total_s = wall * calls
    shares = {k: v / 1e6 / total_s for k, v in parts.items()}
    shares["outside_ops"] = max(0.0, 1 - sum(shares.values()))
    flops = sum(e.flops or 0 for e in events if e.name in MATMUL_OPS) / calls
    sam_parts: dict[str, float] = {}
    for e in events:
        if e.name.startswith("sam/"):
            sam_parts[e.name] = sam_parts.get(e.name, 0.0) + e.cpu_time_total / 1e6 / calls
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device) - start_mem
    else:  # live bytes over time from every allocation and free the profiler saw
        live = peak = 0
        for e in sorted(events, key=lambda e: e.time_range.start):
            live += e.self_cpu_memory_usage
            peak = max(peak, live)
    # ops issued from Python (an aten op not inside another): each pays the dispatch cost at least
    issued = sum(
        1
        for e in events
        if e.name.startswith("aten::") and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::"))
    )
    ranked = sorted(((us, n) for n, us in self_us.items() if not n.startswith(("sam/", "[memory]"))), reverse=True)
    floor = flops / (peak_gflops * 1e9)
    return {
        "profiled_wall_s": wall,
        "shares": shares,
        "top_ops": [[n, us / 1e6 / total_s] for us, n in ranked[:6]],
        "matmul_gflop": flops / 1e9,
        "flop_floor_s": floor,
        "ops_issued": issued / calls,
        "sam_parts_s": sam_parts,
        "peak_mib": peak / 2**20,
    }


def bench_tdmpc2(
    task: str = "dmc/dog-run",
    model_size: int = 5,
    batch_size: int = 256,
    repeats: int = 20,
    warmup: int = 3,
    threads: int = 2,
    device: str = "cpu",
    rho: float = 2.5e-5,
    compile: bool = False,
    profile: bool = True,
) -> dict[str, Any]:
    dev = _prepare(threads, device)
    obs_dim, act_dim = _shapes(task)
    base_cfg = build(
        TDMPC2Config,
        {"task": task, "model_size": model_size, "batch_size": batch_size, "sam.rho": 0.0, "compile": compile},
    )
    torch.manual_seed(0)
    plain = TDMPC2Agent(base_cfg, obs_dim, act_dim, EPISODE, False, dev)
    agents = {"off": plain}
    for mode in ("term", "full"):
        cfg = copy.deepcopy(base_cfg)
        cfg.sam.rho, cfg.sam.mode = rho, mode
        agent = TDMPC2Agent(cfg, obs_dim, act_dim, EPISODE, False, dev)
        agent.load_state_dict(copy.deepcopy(plain.state_dict()))
        agents[mode] = agent
    buffer = _filled_buffer(obs_dim, act_dim, base_cfg)
    rng = np.random.default_rng(0)
    obs = torch.randn(obs_dim)
    cases: dict[str, Callable[[], Any]] = {
        f"update_{k}": (lambda a=a: a.update(buffer.sample(rng))) for k, a in agents.items()
    }
    cases["act"] = lambda: plain.act(obs, t0=False, eval_mode=False)
    cases["replay_sample"] = lambda: buffer.sample(rng)  # the batch each update above also draws
    timed = time_interleaved(cases, repeats, warmup)
    off = timed["update_off"]["median_s"]
    profiles: dict[str, Any] = {}
    if profile:
        peak = profiles["matmul_peak_gflops"] = matmul_peak_gflops(dev)
        overhead = profiles["op_overhead_s"] = op_overhead_s()
        for name, fn in cases.items():
            p = profiles[name] = profile_case(fn, dev, peak)
            median = timed[name]["median_s"]
            p["over_floor"] = median / max(p["flop_floor_s"], 1e-12)
            # FLOP floor + the ops' dispatch cost: what eager execution of the same op sequence
            # costs at least, however fast each kernel
            p["dispatch_floor_s"] = p["ops_issued"] * overhead
            p["over_eager_floor"] = median / max(p["flop_floor_s"] + p["dispatch_floor_s"], 1e-12)
        for mode in ("term", "full"):  # SAM's extra time: its labelled parts, and the rest (mostly its backward)
            extra = timed[f"update_{mode}"]["median_s"] - off
            labelled = profiles[f"update_{mode}"]["sam_parts_s"]
            profiles[f"sam_{mode}_extra"] = {
                "extra_s": extra,
                **labelled,
                "rest_s": extra - sum(labelled.values()),
                "matmul_gflop_ratio": profiles[f"update_{mode}"]["matmul_gflop"]
                / profiles["update_off"]["matmul_gflop"],
            }
    return {
        "benchmark": "tdmpc2",
        "profiles": profiles,
        **_machine(dev),
        "task": task,
        "obs_dim": obs_dim,
        "action_dim": act_dim,
        "model_size": model_size,
        "parameters": plain.model.parameter_counts()["total"],
        "batch_size": batch_size,
        "mppi_iterations": plain.mppi.iterations,
        "sam_rho": rho,
        "compile": compile,
        "repeats": repeats,
        "warmup": warmup,
        "timings": timed,
        "term_over_off": timed["update_term"]["median_s"] / off,
        "full_over_off": timed["update_full"]["median_s"] / off,
    }


def bench_twister(
    task: str = "atari/Pong",
    presets: tuple[str, ...] = ("tiny", "paper"),
    repeats: int = 5,
    warmup: int = 1,
    threads: int = 2,
    device: str = "cpu",
    rho: float = 1e-3,
) -> dict[str, Any]:
    from flatwm.agents.twister import TwisterAgent, TwisterConfig
    from flatwm.buffers import StreamBuffer

    dev = _prepare(threads, device)
    num_actions, obs_shape = 6, (3, 64, 64)
    try:
        from flatwm.envs import make

        env = make(task, 0)
        num_actions, obs_shape = env.action_dim, tuple(env.obs_shape)
        env.close()
    except ImportError:
        pass
    out: dict[str, Any] = {
        "benchmark": "twister",
        **_machine(dev),
        "task": task,
        "sam_rho": rho,
        "repeats": repeats,
        "warmup": warmup,
        "presets": {},
    }
    for preset in presets:
        base = build(TwisterConfig, {"task": task, "preset": preset, "sam.rho": 0.0})
        torch.manual_seed(0)
        plain = TwisterAgent(base, obs_shape, num_actions, dev)
        agents = {"off": plain}
        for target in ("world_model", "dynamics"):
            cfg = copy.deepcopy(base)
            cfg.sam.rho, cfg.sam.target = rho, target
            agent = TwisterAgent(cfg, obs_shape, num_actions, dev)
            agent.load_state_dict(copy.deepcopy(plain.state_dict()))
            agents[f"sam_{target}"] = agent
        g = np.random.default_rng(0)
        buffer = StreamBuffer(4 * base.seq_len, base.seq_len, obs_shape, num_actions)
        for i in range(4 * base.seq_len):
            action = torch.nn.functional.one_hot(torch.tensor(int(g.integers(num_actions))), num_actions).float()
            frame = torch.from_numpy(g.integers(0, 256, obs_shape, dtype=np.uint8))
            buffer.add(frame, action, float(g.integers(2)), 0.0, is_first=i % 100 == 0)
        parts: dict[str, dict[str, list[float]]] = {k: {"world_model": [], "actor_critic": []} for k in agents}

        def run(name: str, agent: TwisterAgent) -> None:
            info = agent.update(buffer.sample(g, base.batch_size))
            parts[name]["world_model"].append(info["time/world_model_s"])
            parts[name]["actor_critic"].append(info["time/actor_critic_s"])

        cases: dict[str, Callable[[], Any]] = {f"update_{k}": (lambda k=k, a=a: run(k, a)) for k, a in agents.items()}
        frame = torch.from_numpy(g.integers(0, 256, obs_shape, dtype=np.uint8))
        plain.act(frame, t0=True, eval_mode=False)
        cases["act"] = lambda: plain.act(frame, t0=False, eval_mode=False)
        timed = time_interleaved(cases, repeats, warmup)
        split = {k: {part: statistics.median(v[warmup:]) for part, v in p.items()} for k, p in parts.items()}
        off = timed["update_off"]["median_s"]
        out["presets"][preset] = {
            "parameters": plain.parameter_counts(),
            "batch_size": base.batch_size,
            "seq_len": base.seq_len,
            "timings": timed,
            "parts_median_s": split,
            "sam_world_model_over_off": timed["update_sam_world_model"]["median_s"] / off,
            "sam_dynamics_over_off": timed["update_sam_dynamics"]["median_s"] / off,
            "sam_world_model_part_over_off": split["sam_world_model"]["world_model"] / split["off"]["world_model"],
            "sam_dynamics_part_over_off": split["sam_dynamics"]["world_model"] / split["off"]["world_model"],
        }
    return out
