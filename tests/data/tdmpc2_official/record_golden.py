"""Record golden values from the official TD-MPC2 (nicklashansen/tdmpc2, commit e9f5932).

Run it with the official code on the path and its dependencies installed (torch, tensordict
0.8.3, hydra-core, omegaconf), not with flatwm's:

    /work/venvs/tdmpc2-official/bin/python tests/data/tdmpc2_official/record_golden.py \
        --official /work/official/tdmpc2 --official-old /work/official/tdmpc2-old

(Recorded with torch 2.13.0 on CPU, tensordict 0.8.3, torchrl 0.8.1, hydra-core 1.3.2, numpy 1.26.)
The local copy of the official code needs these edits first, none of which changes what it
computes:
- CUDA made optional: the ``cuda:0`` devices in tdmpc2.py, common/buffer.py and common/scale.py
  become ``cuda:0`` only when ``torch.cuda.is_available()``, as do Adam's ``capturable=True``
  (tdmpc2.py), ``torch.cuda.mem_get_info`` (common/buffer.py) and the CUDA asserts of train.py
  and evaluate.py;
- float64: ``_estimate_value`` in tdmpc2.py creates its ``termination`` zeros as float32, which
  makes ``discount * (1 - termination)`` float32 (exact in a float32 run, a 1e-8 rounding of the
  discount in a float64 one); create them with ``dtype=z.dtype``.
The old checkout (603b67c^) is only imported for its world model and needs no edit.

What it writes beside itself:
- ``official_tiny.pt``: an official checkpoint, written by the official ``TDMPC2.save``, of a
  small model (the model-size-1 preset with widths cut to enc_dim=32, mlp_dim=32, latent_dim=16
  and num_q=3, so that the file stays ~170 KB; walker-walk's dims: 24 observations, 6 actions;
  dropout 0, so every draw is one that flatwm replays) whose weights are perturbed away from the
  initialisation (zero output layers would leave most gradients zero).
- ``official_tiny_episodic.pt``: the same with a termination head (``episodic=true``), and
  batches with terminations.
- ``golden.pt``: per model (``plain``, ``episodic``) the fixed batches and, computed by the
  official code in float64 from those weights: per update the logged losses and norms, per tensor statistics of the gradients that
  reach each optimizer and of every weight after the last update (at the default clip 20 and
  at an active clip 0.5 for the plain model), the planned actions and warm-start means of three MPPI decisions, and
  the value estimates of given action sequences.
- ``layouts.json``: the official state dict's key -> shape at model sizes 1 and 5 (full widths).
- ``official_old_layout.pt``: a checkpoint of the same small model as the official code wrote it
  before it moved to tensordict ensembles (``_Qs.params.<n>``, ``_target_Qs.params.<n>``; most
  published checkpoints are in this layout), built at commit 603b67c^ (``--official-old``), with
  ``golden.pt["old_layout"]`` the statistics of that state dict after the official
  ``api_model_conversion`` has renamed it into today's layout.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import torch

HERE = Path(__file__).resolve().parent
OBS, ACT, EPISODE_LENGTH, H, B = 24, 6, 500, 3, 16
TINY = {"enc_dim": 32, "mlp_dim": 32, "latent_dim": 16, "num_q": 3, "dropout": 0.0, "batch_size": B}
UPDATES = 3


def official_cfg(model_size: int, overrides: dict[str, Any]) -> Any:
    import hydra.utils
    from omegaconf import OmegaConf

    hydra.utils.get_original_cwd = lambda: "."  # parse_cfg only uses it to name a work dir
    from common.parser import parse_cfg

    cfg = OmegaConf.load(Path(sys.path[0]) / "config.yaml")
    cfg.task, cfg.model_size, cfg.compile = "walker-walk", model_size, False
    cfg = parse_cfg(cfg)
    cfg.obs_shape, cfg.action_dim, cfg.episode_length = {"state": (OBS,)}, ACT, EPISODE_LENGTH
    for key, value in overrides.items():
        setattr(cfg, key, value)
    return cfg


def stats(t: torch.Tensor) -> torch.Tensor:
    """sum, sum of |x|, L2 norm and the first 8 entries of ``t``, in float64."""
    flat = t.detach().double().flatten()
    head = torch.zeros(8, dtype=torch.float64)
    head[: min(8, flat.numel())] = flat[:8]
    return torch.cat([torch.stack([flat.sum(), flat.abs().sum(), flat.norm()]), head])


def table(rows: dict[str, torch.Tensor]) -> dict[str, Any]:
    """``stats`` rows stacked into one tensor (one storage, not one per tensor, keeps the file small)."""
    return {"names": list(rows), "stats": torch.stack(list(rows.values()))}


def float64_agent(weights: Path, overrides: dict[str, Any]) -> Any:
    from tdmpc2 import TDMPC2

    torch.set_default_dtype(torch.float64)
    agent = TDMPC2(official_cfg(1, {**TINY, **overrides}))
    agent.scale.double()
    agent.load(str(weights))
    return agent


def run_updates(
    weights: Path, extra: dict[str, Any], batches: list[dict[str, torch.Tensor]], clip: float, seed: int
) -> dict[str, Any]:
    agent = float64_agent(weights, {**extra, "grad_clip_norm": clip})
    names = {id(p): n for n, p in agent.model.named_parameters()}
    grads: list[dict[str, torch.Tensor]] = []

    def recording(optim: torch.optim.Optimizer) -> None:
        step = optim.step

        def wrapped(*args: Any, **kwargs: Any) -> Any:
            grads[-1].update({names[id(p)]: stats(p.grad) for g in optim.param_groups for p in g["params"]})
            return step(*args, **kwargs)

        optim.step = wrapped  # type: ignore[method-assign]

    recording(agent.optim)
    recording(agent.pi_optim)
    torch.manual_seed(seed)
    infos = []
    for batch in batches:
        grads.append({})
        info = agent._update(batch["obs"], batch["action"], batch["reward"], batch["terminated"])
        infos.append({k: float(v) for k, v in info.items()})
    params = {
        k: stats(v)
        for k, v in agent.model.state_dict().items()
        if isinstance(v, torch.Tensor) and v.is_floating_point()
    }
    return {"infos": infos, "grads": [table(g) for g in grads], "params": table(params)}


def run_plans(weights: Path, extra: dict[str, Any], obs: torch.Tensor, seed: int) -> dict[str, Any]:
    agent = float64_agent(weights, extra)
    torch.manual_seed(seed)
    actions, means = [], []
    for t, eval_mode in enumerate((False, False, True)):
        actions.append(agent.act(obs[t], t0=t == 0, eval_mode=eval_mode))
        means.append(agent._prev_mean.clone())
    return {"eval_mode": [False, False, True], "actions": torch.stack(actions), "means": torch.stack(means)}


def run_values(weights: Path, extra: dict[str, Any], obs: torch.Tensor, grid: torch.Tensor, seed: int) -> torch.Tensor:
    agent = float64_agent(weights, extra)
    with torch.no_grad():
        z = agent.model.encode(obs.unsqueeze(0), None).expand(agent.cfg.num_samples, -1)
        torch.manual_seed(seed)
        return agent._estimate_value(z, grid.double() / 64, None).squeeze(1)


def record_variant(name: str, extra: dict[str, Any], clips: tuple[float, ...], seed: int) -> dict[str, Any]:
    """Save a perturbed small model as ``name`` with the official ``save``; then the golden values
    of updates at each clip in ``clips``, of planning and of value estimates from it."""
    from tdmpc2 import TDMPC2

    torch.set_default_dtype(torch.float32)  # the checkpoint as published ones are: float32
    torch.manual_seed(seed)
    agent = TDMPC2(official_cfg(1, {**TINY, **extra}))
    with torch.no_grad():  # off the initialisation, live and target Q-heads apart
        for p in agent.model.parameters():
            p.add_(0.05 * torch.randn_like(p))
        agent.model._target_Qs_params.data.copy_(agent.model._Qs.params.data)
        for p in agent.model._target_Qs_params.values(True, True):
            p.add_(0.02 * torch.randn_like(p))
    weights = HERE / name
    agent.save(str(weights))

    g = torch.Generator().manual_seed(seed + 1)
    episodic = bool(extra.get("episodic"))
    batches = [
        {
            "obs": torch.randn(H + 1, B, OBS, generator=g),
            "action": torch.rand(H, B, ACT, generator=g) * 2 - 1,
            "reward": torch.rand(H, B, 1, generator=g) * 4 - 2,
            "terminated": (torch.rand(H, B, 1, generator=g) < 0.2).float() if episodic else torch.zeros(H, B, 1),
        }
        for _ in range(UPDATES)
    ]
    plan_obs = torch.randn(3, OBS, generator=g)
    grid = torch.randint(-64, 65, (H, agent.cfg.num_samples, ACT), generator=g, dtype=torch.int8)
    as64 = [{k: v.double() for k, v in b.items()} for b in batches]
    return {
        "weights": name,
        "episodic": episodic,
        "batches": batches,
        "updates": {str(clip): run_updates(weights, extra, as64, clip, seed=7) for clip in clips},
        "plan_obs": plan_obs,
        "plans": run_plans(weights, extra, plan_obs.double(), seed=11),
        "value_grid": grid,
        "values": run_values(weights, extra, plan_obs[0].double(), grid, seed=13),
    }


def record_old_layout(old: Path) -> dict[str, torch.Tensor]:
    """A model built by the official code before its tensordict ensembles (``old``: a checkout of
    603b67c^), saved as it saved its checkpoints, and that state dict renamed by today's official
    ``api_model_conversion``: the statistics of each converted tensor."""
    sys.path.insert(0, str(old / "tdmpc2"))
    from common.world_model import WorldModel

    torch.manual_seed(3)
    model = WorldModel(official_cfg(1, TINY))
    with torch.no_grad():
        for p in model.parameters():  # live and target Q-heads each their own noise
            p.add_(0.05 * torch.randn_like(p))
    torch.save({"model": model.state_dict()}, HERE / "official_old_layout.pt")
    saved = dict(model.state_dict())
    for name in [m for m in sys.modules if m.split(".")[0] in ("common", "tdmpc2")]:
        del sys.modules[name]  # today's official modules of the same names come next
    sys.path.pop(0)
    return saved


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--official", type=Path, required=True, help="a checkout of nicklashansen/tdmpc2")
    parser.add_argument("--official-old", type=Path, required=True, help="a checkout of it at 603b67c^")
    args = parser.parse_args()
    old_state = record_old_layout(args.official_old)
    sys.path.insert(0, str(args.official / "tdmpc2"))
    from common.layers import api_model_conversion

    from tdmpc2 import TDMPC2

    layouts = {}
    for size in (1, 5):
        model = TDMPC2(official_cfg(size, {})).model
        layouts[str(size)] = {k: list(v.shape) for k, v in model.state_dict().items() if isinstance(v, torch.Tensor)}
    (HERE / "layouts.json").write_text(json.dumps(layouts, indent=0, sort_keys=True) + "\n")

    converted = api_model_conversion(TDMPC2(official_cfg(1, TINY)).model.state_dict(), old_state)
    golden = {
        "old_layout": table(
            {k: stats(v) for k, v in converted.items() if torch.is_tensor(v) and v.is_floating_point()}
        ),
        "plain": record_variant("official_tiny.pt", {}, (20.0, 0.5), seed=0),
        "episodic": record_variant("official_tiny_episodic.pt", {"episodic": True}, (20.0,), seed=1),
    }
    torch.save(golden, HERE / "golden.pt")
    print({p.name: p.stat().st_size for p in sorted(HERE.iterdir()) if p.suffix in (".pt", ".json")})


if __name__ == "__main__":
    main()
