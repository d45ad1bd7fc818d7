"""The TD-MPC2 agent (Hansen et al., 2024) with SAM attachable to one part of its training.

The update is the official one: a latent rollout of ``horizon`` steps from the encoded first
observation; consistency (dynamics), reward, value and termination losses with coefficients
20 / 0.1 / 0.1 / 1 and rho^t weights; TD targets from the min of two random target Q-heads; one
Adam step on the world model (encoder at 0.3x lr, grad-norm clip 20); then a separate policy
step on the detached latents; then the EMA of the Q-heads. SAM (``sam.*``) changes only what
its ``target`` names: by default the dynamics weights and the consistency loss; ``world_model``
perturbs every world-model weight along the whole world-model loss and takes its gradient there.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from flatwm.agents.tdmpc2_config import (
    SAM_TARGETS,
    TDMPC2Config,
    discount_for,
)
from flatwm.optim import adam, sam_loss
from flatwm.planners.mppi import MPPIConfig, plan, two_heads
from flatwm.rng import replayed, rng_snapshot
from flatwm.world_models.tdmpc2 import TDMPC2WorldModel, WorldModelDims


class RunningScale:
    """EMA of the 5-95 percentile range of the policy's Q estimates (at least 1)."""

    def __init__(self, tau: float, device: torch.device) -> None:
        self.tau = tau
        self.value = torch.ones((), device=device)

    def update(self, x: Tensor) -> None:
        x = x.detach().flatten()
        if x.dtype not in (torch.float32, torch.float64):  # quantile takes neither half type
            x = x.float()
        q = torch.quantile(x, x.new_tensor([0.05, 0.95]))
        self.value = torch.lerp(self.value, (q[1] - q[0]).clamp(min=1.0).to(self.value), self.tau)

    def __call__(self, x: Tensor) -> Tensor:
        return x / self.value


class TDMPC2Agent:
    def __init__(
        self,
        cfg: TDMPC2Config,
        obs_dim: int,
        action_dim: int,
        episode_length: int,
        episodic: bool,
        device: torch.device,
    ) -> None:
        self.cfg, self.device, self.episodic = cfg, device, episodic
        self.dims = WorldModelDims(
            obs_dim=obs_dim,
            action_dim=action_dim,
            latent_dim=cfg.latent_dim,
            enc_dim=cfg.enc_dim,
            num_enc_layers=cfg.num_enc_layers,
            mlp_dim=cfg.mlp_dim,
            num_q=cfg.num_q,
            num_bins=cfg.num_bins,
            vmin=cfg.vmin,
            vmax=cfg.vmax,
            simnorm_dim=cfg.simnorm_dim,
            dropout=cfg.dropout,
            log_std_min=cfg.log_std_min,
            log_std_max=cfg.log_std_max,
            episodic=episodic,
        )
        self.model = TDMPC2WorldModel(self.dims).to(device).eval()
        m = self.model
        if cfg.compile:
            # SAM backpropagates the first pass with retain_graph=True, which donated buffers forbid
            import torch._dynamo.config as dynamo_config
            import torch._functorch.config as functorch_config

            functorch_config.donated_buffer = False
            # the networks share their layers' code, one compiled variant per shape and network
            dynamo_config.recompile_limit = max(dynamo_config.recompile_limit, 64)
            # in place, so parameter names (and checkpoints) stay as they are
            for net in (m.encoder, m.dynamics, m.reward_head, m.pi_head, *m.Qs.heads, *m.target_Qs.heads):
                net.compile()
            if m.termination_head is not None:
                m.termination_head.compile()
        groups = [
            {"params": list(m.encoder.parameters()), "lr": cfg.lr * cfg.enc_lr_scale},
            {"params": list(m.dynamics.parameters())},
            {"params": list(m.reward_head.parameters())},
            {"params": list(m.termination_head.parameters()) if m.termination_head is not None else []},
            {"params": list(m.Qs.parameters())},
        ]
        self.optim = adam(groups, lr=cfg.lr)
        self.pi_optim = adam(m.pi_head.parameters(), lr=cfg.lr, eps=1e-5)
        self.scale = RunningScale(cfg.tau, device)
        self.discount = discount_for(episode_length, cfg)
        self.mppi = MPPIConfig(
            horizon=cfg.horizon,
            iterations=cfg.iterations + 2 * int(action_dim >= 20),
            num_samples=cfg.num_samples,
            num_elites=cfg.num_elites,
            num_pi_trajs=cfg.num_pi_trajs,
            min_std=cfg.min_std,
            max_std=cfg.max_std,
            temperature=cfg.temperature,
        )
        self._prev_mean: Tensor | None = None
        self.updates = 0

    # ---- acting ---------------------------------------------------------------------------

    @torch.no_grad()
    def act(self, obs: Tensor, t0: bool, eval_mode: bool) -> Tensor:
        z = self.model.encode(obs.to(self.device, torch.float32).unsqueeze(0))
        if self.cfg.mpc:
            action, self._prev_mean = plan(
                self.model, z, None if t0 else self._prev_mean, self.mppi, self.discount, eval_mode
            )
            return action.cpu()
        action, info = self.model.pi(z)
        return (info["mean"] if eval_mode else action)[0].cpu()

    @torch.no_grad()
    def value_estimate(self, obs: Tensor) -> float:
        """V-hat(s) = the mean over Q-heads of Q(z, mean policy action), z the encoded ``obs`` (the
        policy's noise is drawn, as when acting)."""
        return float(self._values(obs.unsqueeze(0))[0])

    def _values(self, obs: Tensor) -> Tensor:
        z = self.model.encode(obs.to(self.device, torch.float32))
        _, info = self.model.pi(z)
        return self.model.two_hot.decode(self.model.Q(z, info["mean"])).mean(0).reshape(-1)  # heads averaged

    @torch.no_grad()
    def value_estimates(self, obs: Tensor) -> Tensor:
        """V-hat of each of a batch of observations (B, ...) -> (B,), float64 on the CPU. The encoder
        has no memory, so an episode's states can be valued after it, all at once. The policy's noise
        draws are undone, so valuing leaves every later random draw of the run as it was."""
        with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
            return torch.cat([self._values(chunk).double().cpu() for chunk in obs.split(512)])

    # ---- learning -------------------------------------------------------------------------

    def _params(self, components: tuple[str, ...]) -> dict[str, Tensor]:
        """Flat ``{component/name: tensor}`` of the named components' live parameters."""
        return {f"{c}/{n}": p for c in components for n, p in self.model.component(c).named_parameters()}

    @staticmethod
    def _split(params: Mapping[str, Tensor] | None) -> dict[str, dict[str, Tensor]]:
        out: dict[str, dict[str, Tensor]] = {}
        for key, value in (params or {}).items():
            component, _, name = key.partition("/")
            out.setdefault(component, {})[name] = value
        return out

    def _weights(self, horizon: int) -> list[float]:
        return [self.cfg.rho**t for t in range(horizon)]

    @torch.no_grad()
    def _targets(self, batch: dict[str, Tensor], enc: dict[str, Tensor] | None) -> tuple[Tensor, Tensor]:
        """Encoded next observations and TD targets r + discount * (1 - term) * min of two target heads."""
        m = self.model
        next_z = m.encode(batch["obs"][1:], enc)
        action, _ = m.pi(next_z)
        q = m.Q_value(next_z, action, two_heads(self.cfg.num_q), "min", target=True)
        return next_z, batch["reward"] + self.discount * (1 - batch["terminated"]) * q

    def _consistency(
        self, z0: Tensor, batch: dict[str, Tensor], next_z: Tensor, dyn: dict[str, Tensor] | None
    ) -> tuple[Tensor, Tensor]:
        zs, z, loss = [z0], z0, z0.new_zeros(())
        for t, w in enumerate(self._weights(batch["action"].shape[0])):
            z = self.model.next(z, batch["action"][t], dyn)
            loss = loss + F.mse_loss(z, next_z[t]) * w
            zs.append(z)
        return loss / len(zs[1:]), torch.stack(zs)

    def _head_losses(
        self, zs: Tensor, batch: dict[str, Tensor], td: Tensor, p: dict[str, dict[str, Tensor]]
    ) -> dict[str, Tensor]:
        m, h = self.model, batch["action"].shape[0]
        weights = zs.new_tensor(self._weights(h))
        reward_ce = m.two_hot.cross_entropy(m.reward(zs[:-1], batch["action"], p.get("reward")), batch["reward"])
        qs = m.Q(zs[:-1], batch["action"], params=p.get("Qs"))  # (num_q, H, B, bins)
        value_ce = m.two_hot.cross_entropy(qs, td.unsqueeze(0).expand(qs.shape[0], *td.shape))
        out = {
            "reward": (reward_ce.mean(dim=(1, 2)) * weights).sum() / h,
            "value": (value_ce.mean(dim=(2, 3)) * weights).sum() / (h * qs.shape[0]),
        }
        if m.termination_head is not None:
            logits = m.termination(zs[1:], p.get("termination"))
            out["termination"] = F.binary_cross_entropy_with_logits(logits, batch["terminated"])
        return out

    def _model_losses(
        self, batch: dict[str, Tensor], flat: Mapping[str, Tensor] | None
    ) -> tuple[dict[str, Tensor], dict[str, Any]]:
        """Every world-model loss term from scratch, with any components replaced by ``flat``."""
        p = self._split(flat)
        next_z, td = self._targets(batch, p.get("encoder"))
        z0 = self.model.encode(batch["obs"][0], p.get("encoder"))
        consistency, zs = self._consistency(z0, batch, next_z, p.get("dynamics"))
        heads_rng = rng_snapshot(self.device)
        terms = {"consistency": consistency, **self._head_losses(zs, batch, td, p)}
        return terms, {"z0": z0, "zs": zs, "next_z": next_z, "td": td, "heads_rng": heads_rng}

    def _scales(self, terms: Mapping[str, Tensor]) -> dict[str, float]:
        c = self.cfg
        all_scales = {
            "consistency": c.consistency_coef,
            "reward": c.reward_coef,
            "value": c.value_coef,
            "termination": c.termination_coef,
        }
        return {k: all_scales[k] for k in terms}

    def _reevaluate_terms(self, batch: dict[str, Tensor], cache: dict[str, Any]):  # noqa: ANN202
        """The target terms alone at perturbed weights, reusing everything else from the first pass."""
        components, _ = SAM_TARGETS[self.cfg.sam.target]

        def again(flat: dict[str, Tensor]) -> dict[str, Tensor]:
            p = self._split(flat)
            if "dynamics" in components:
                z0, next_z = cache["z0"], cache["next_z"]
                if "encoder" in components:  # the latents and their targets move with the encoder
                    z0 = self.model.encode(batch["obs"][0], p["encoder"])
                    with torch.no_grad():
                        next_z = self.model.encode(batch["obs"][1:], p["encoder"])
                return {"consistency": self._consistency(z0, batch, next_z, p["dynamics"])[0]}
            with replayed(cache["heads_rng"]):  # the same dropout masks as the first pass
                heads = self._head_losses(cache["zs"], batch, cache["td"], p)
            return {"reward": heads["reward"], "value": heads["value"]}

        return again

    def world_model_objective(
        self, batch: dict[str, Tensor]
    ) -> tuple[Tensor, dict[str, Tensor], dict[str, Any], dict[str, float]]:
        """The scalar whose gradient trains the world model in this update (SAM included), the
        loss terms at ``w``, the first pass's intermediates, and SAM's statistics."""
        sam = self.cfg.sam
        components, target_terms = SAM_TARGETS[sam.target]
        if self.model.termination_head is None:  # a task without terminations has neither
            components = tuple(c for c in components if c != "termination")
            target_terms = tuple(t for t in target_terms if t != "termination")
        start_rng = rng_snapshot(self.device)
        terms, cache = self._model_losses(batch, None)
        scales = self._scales(terms)
        if sam.target == "policy":  # SAM acts in the policy step instead
            return sum(scales[k] * v for k, v in terms.items()), terms, cache, {}

        def recompute_all(flat: dict[str, Tensor]) -> dict[str, Tensor]:
            with replayed(start_rng):  # the same draws as the first pass: targets' noise, dropout
                return self._model_losses(batch, flat)[0]

        # every term is sharpened on world_model: its second pass is the whole loss
        again = recompute_all if sam.target == "world_model" else self._reevaluate_terms(batch, cache)
        total, stats = sam_loss(
            sam,
            self.updates,
            terms,
            scales,
            target_terms,
            self._params(components),
            again,
            recompute_all,
        )
        return total, terms, cache, stats

    def update(self, batch: dict[str, Tensor]) -> dict[str, float]:
        """One TD-MPC2 update on a replay batch (time-major, see EpisodeBuffer.sample)."""
        cfg, m = self.cfg, self.model
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        m.train()
        total, terms, cache, sam_stats = self.world_model_objective(batch)
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(m.parameters(), cfg.grad_clip_norm)
        self.optim.step()
        pi_info = self._update_pi(cache["zs"].detach())
        sam_stats.update(pi_info.pop("sam", {}))
        m.soft_update_target_Q(cfg.tau)
        m.eval()
        self.updates += 1
        info = {f"{k}_loss": float(v.detach()) for k, v in terms.items()}
        info.update(total_loss=float(total.detach()), grad_norm=float(grad_norm), **pi_info, **sam_stats)
        return info

    def _policy_loss(
        self, zs: Tensor, eps: Tensor, heads: list[int], pi: dict[str, Tensor] | None, update_scale: bool
    ) -> tuple[Tensor, dict[str, Tensor]]:
        action, info = self.model.pi(zs, eps, pi)
        qs = self.model.Q_value(zs, action, heads, "avg", detach=True)
        if update_scale:
            self.scale.update(qs[0])
        qs = self.scale(qs)
        weights = zs.new_tensor(self._weights(zs.shape[0]))
        loss = (-(self.cfg.entropy_coef * info["scaled_entropy"] + qs).mean(dim=(1, 2)) * weights).mean()
        return loss, info

    def _update_pi(self, zs: Tensor) -> dict[str, Any]:
        cfg = self.cfg
        # draw the noise and the head pair once, so a SAM pass sees the same objective
        eps = torch.randn(*zs.shape[:-1], self.dims.action_dim, device=zs.device, dtype=zs.dtype)
        heads = two_heads(cfg.num_q)
        rng = rng_snapshot(self.device)
        loss, info = self._policy_loss(zs, eps, heads, None, update_scale=True)
        total, stats = loss, {}
        if cfg.sam.target == "policy":

            def again(flat: dict[str, Tensor]) -> dict[str, Tensor]:
                with replayed(rng):  # the same Q dropout masks
                    return {"policy": self._policy_loss(zs, eps, heads, self._split(flat)["pi"], update_scale=False)[0]}

            total, stats = sam_loss(
                cfg.sam,
                self.updates,
                {"policy": loss},
                {"policy": 1.0},
                ("policy",),
                self._params(("pi",)),
                again,
                again,
            )
        self.pi_optim.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.pi_head.parameters(), cfg.grad_clip_norm)
        self.pi_optim.step()
        # as official: else the next update's world-model clip norm (over all parameters) counts it
        self.pi_optim.zero_grad(set_to_none=True)
        return {
            "pi_loss": float(loss.detach()),
            "pi_grad_norm": float(grad_norm),
            "pi_entropy": float(info["entropy"].detach().mean()),
            "pi_scale": float(self.scale.value),
            "sam": stats,
        }

    # ---- diagnostics ----------------------------------------------------------------------

    def dynamics_loss(self, batch: dict[str, Tensor]) -> tuple[Callable[[], Tensor], dict[str, Tensor], Tensor]:
        """The consistency loss on ``batch`` as a zero-argument function of the live dynamics
        weights (encoder outputs held fixed), those weights, and each sample's one-step error."""
        batch = {k: v.to(self.device) for k, v in batch.items()}
        with torch.no_grad():
            z0 = self.model.encode(batch["obs"][0])
            next_z = self.model.encode(batch["obs"][1:])
            one_step = ((self.model.next(z0, batch["action"][0]) - next_z[0]) ** 2).mean(-1)

        def loss() -> Tensor:
            return self._consistency(z0, batch, next_z, None)[0]

        return loss, dict(self.model.dynamics.named_parameters()), one_step

    # ---- state ----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optim": self.optim.state_dict(),
            "pi_optim": self.pi_optim.state_dict(),
            "scale": self.scale.value.detach().cpu(),
            "prev_mean": None if self._prev_mean is None else self._prev_mean.cpu(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optim.load_state_dict(state["optim"])
        self.pi_optim.load_state_dict(state["pi_optim"])
        self.scale.value = state["scale"].to(self.device)
        self._prev_mean = None if state["prev_mean"] is None else state["prev_mean"].to(self.device)
        self.updates = int(state["updates"])


# ---- the agent registry's interface ---------------------------------------------------------

Config = TDMPC2Config
LOOP = "episodes"  # trained on whole episodes (flatwm.train.loop)


def _episodic(cfg: TDMPC2Config, env_episodic: bool) -> bool:
    return env_episodic if str(cfg.episodic).lower() == "auto" else str(cfg.episodic).lower() == "true"


def make_agent(cfg: TDMPC2Config, env: Any, device: torch.device) -> TDMPC2Agent:
    return TDMPC2Agent(cfg, env.obs_dim, env.action_dim, env.max_episode_steps, _episodic(cfg, env.episodic), device)


def replay(cfg: TDMPC2Config, state: dict[str, Any]) -> tuple[Callable[[Any], dict[str, Tensor]], int]:
    """A sampler of training batches from a checkpoint's replay, and the transitions it holds."""
    from flatwm.buffers import EpisodeBuffer

    buffer = EpisodeBuffer(state["capacity"], cfg.horizon, cfg.batch_size)
    buffer.load_state_dict(state)
    return buffer.sample, buffer.transitions


def describe(cfg: TDMPC2Config, env: Any, agent: TDMPC2Agent | None = None) -> dict[str, Any]:
    """Shapes, derived settings and learnable-parameter counts per component (no targets)."""
    agent = agent or make_agent(cfg, env, torch.device("cpu"))
    counts = agent.model.parameter_counts()
    return {
        "agent": "tdmpc2",
        "task": cfg.task,
        "model_size": cfg.model_size,
        "obs_dim": env.obs_dim,
        "action_dim": env.action_dim,
        "episode_length": env.max_episode_steps,
        "episodic": agent.episodic,
        "discount": agent.discount,
        "mppi_iterations": agent.mppi.iterations,
        "sam": dataclasses.asdict(cfg.sam),
        "parameters": counts,
    }
