"""TD-MPC2's run config (the official keys and defaults, and SAM's), the paper's per-suite
settings, and the discount the official code derives from the episode length."""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from typing import ClassVar

from flatwm.config import (
    ConfigError,
    RunConfig,
    above,
    at_least,
    at_least_or_auto,
    check_ranges,
    choose,
    option,
    within,
)
from flatwm.optim import SAMConfig
from flatwm.world_models.tdmpc2 import MODEL_SIZES

# sam.target -> (world-model components perturbed, loss terms sharpened); the paper's Table 7,
# and world_model: standard SAM on the whole world-model loss (termination where the task has it)
SAM_TARGETS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "dynamics": (("dynamics",), ("consistency",)),
    "dynamics+encoder": (("encoder", "dynamics"), ("consistency",)),
    "reward_value": (("reward", "Qs"), ("reward", "value")),
    "policy": (("pi",), ("policy",)),
    "world_model": (
        ("encoder", "dynamics", "reward", "termination", "Qs"),
        ("consistency", "reward", "value", "termination"),
    ),
}
# the paper's radius per suite (Table 4); suites it did not run use the DMC settings
PAPER_RHO = {"dmc": 2.5e-5, "humanoidbench": 1.25e-3, "humanoidbench-sit": 5.0e-3}
BUFFER_SIZE = {"dmc": 1_000_000, "humanoidbench": 3_000_000}  # the official baselines' replay
SUITES = ("auto", "dmc", "humanoidbench")
# the official HumanoidBench's Gymnasium ids: <robot>-<task>-v0
HUMANOIDBENCH_GYM_ID = re.compile(r"(h1|h1hand|h1simplehand|h1strong|h1touch|g1)-\w+-v\d+")
# a temporal weight this small weighs away every step after the first: more likely a SAM radius
# typed as rho= instead of sam.rho= (the paper's radii are 2.5e-5 to 5e-3)
RHO_LOOKS_LIKE_A_RADIUS = 0.05
DIM_KEYS = ("enc_dim", "mlp_dim", "latent_dim", "num_enc_layers", "num_q")


def task_suite(task: str, suite: str = "auto") -> str:
    """The suite whose paper settings ``task`` takes: ``suite`` itself unless it is ``auto``, then
    humanoidbench for ``humanoidbench/`` tasks and the official package's ids (``gym/h1hand-walk-v0``),
    else dmc."""
    if suite != "auto":
        return choose("suite", suite, SUITES[1:])
    prefix, _, name = task.partition("/")
    if prefix == "humanoidbench" or (prefix == "gym" and HUMANOIDBENCH_GYM_ID.fullmatch(name)):
        return "humanoidbench"
    return "dmc"


def paper_rho(task: str, suite: str = "auto") -> float:
    suite = task_suite(task, suite)
    if suite == "humanoidbench" and re.search(r"sit[_-](simple|hard)", task):
        return PAPER_RHO["humanoidbench-sit"]
    return PAPER_RHO[suite]


@dataclass
class TDMPC2Config(RunConfig):
    # training (official names and defaults)
    batch_size: int = option(256, "sequences per update")
    reward_coef: float = option(0.1, "weight of the reward loss")
    value_coef: float = option(0.1, "weight of the value loss")
    termination_coef: float = option(1.0, "weight of the termination loss (episodic tasks)")
    consistency_coef: float = option(20.0, "weight of the consistency (dynamics) loss")
    rho: float = option(0.5, "temporal weight rho^t of the losses along the rollout (not SAM's radius)")
    lr: float = option(3e-4, "Adam learning rate")
    enc_lr_scale: float = option(0.3, "encoder learning rate as a fraction of lr")
    grad_clip_norm: float = option(20.0, "gradient-norm clip for the world model and the policy")
    tau: float = option(0.01, "EMA rate of the target Q-heads and of the value scale")
    discount_denom: float = option(5.0, "discount = (L/denom - 1) / (L/denom) for episode length L")
    discount_min: float = option(0.95, "lower clip of the discount")
    discount_max: float = option(0.995, "upper clip of the discount")
    suite: str = option(
        "auto",
        "whose paper settings (SAM radius, replay size) the task takes: dmc, humanoidbench, or auto "
        "(humanoidbench for humanoidbench/ tasks and HumanoidBench's gym ids such as gym/h1hand-walk-v0; else dmc)",
    )
    buffer_size: int = option(
        -1, "replay capacity in steps (min with steps); -1: the suite's (HumanoidBench's baseline: 3M; else 1M)"
    )
    seed_steps: int = option(-1, "random-action steps before learning; -1: max(1000, 5 x episode length)")
    eval_first: bool = option(True, "evaluate before learning, at step 0, as the official trainer does")
    # planning
    mpc: bool = option(True, "plan with MPPI; false acts with the policy prior")
    iterations: int = option(6, "MPPI iterations (+2 when the action has >= 20 dimensions)")
    num_samples: int = option(512, "MPPI samples per iteration")
    num_elites: int = option(64, "MPPI elites")
    num_pi_trajs: int = option(24, "policy-prior trajectories among the samples")
    horizon: int = option(3, "planning and training rollout horizon")
    min_std: float = option(0.05, "MPPI minimum std")
    max_std: float = option(2.0, "MPPI maximum (initial) std")
    temperature: float = option(0.5, "MPPI temperature")
    # actor
    log_std_min: float = option(-10.0, "policy log-std lower bound")
    log_std_max: float = option(2.0, "policy log-std upper bound")
    entropy_coef: float = option(1e-4, "policy entropy coefficient")
    # critic
    num_bins: int = option(101, "two-hot bins")
    vmin: float = option(-10.0, "lowest bin (symlog space)")
    vmax: float = option(10.0, "highest bin (symlog space)")
    # architecture
    model_size: int = option(5, "official size preset: 1, 5, 19, 48 or 317 (millions of parameters)")
    num_enc_layers: int = option(-1, "encoder layers; -1: from model_size")
    enc_dim: int = option(-1, "encoder width; -1: from model_size")
    mlp_dim: int = option(-1, "width of dynamics, reward, Q and policy MLPs; -1: from model_size")
    latent_dim: int = option(-1, "latent size; -1: from model_size")
    num_q: int = option(-1, "Q-heads; -1: from model_size")
    dropout: float = option(0.01, "dropout in the first layer of each Q-head")
    simnorm_dim: int = option(8, "SimNorm group size")
    episodic: str = option("auto", "termination head: true, false, or auto (from the environment)")
    compile: bool = option(False, "torch.compile each network (worth it on GPUs; off by default on CPU)")
    init: str = option(
        "", "start from an official TD-MPC2 checkpoint (.pt): its world model and policy, fresh optimizers"
    )
    # SAM
    sam: SAMConfig = option(SAMConfig(rho=-1.0), "SAM on one part of training (sam.rho=-1: the paper's radius)")
    SUITES: ClassVar[tuple[str, ...]] = ("dmc", "gym", "humanoidbench")  # continuous actions

    def __post_init__(self) -> None:
        super().__post_init__()
        check_ranges(
            self,
            {
                "batch_size": at_least(1),
                **{f"{k}_coef": at_least(0) for k in ("reward", "value", "termination", "consistency", "entropy")},
                "rho": within(0, 1),
                "lr": above(0),
                "enc_lr_scale": at_least(0),
                "grad_clip_norm": above(0),
                "tau": within(0, 1),
                "discount_denom": above(0),
                "discount_min": within(0, 1),
                "discount_max": within(self.discount_min, 1),
                "seed_steps": at_least_or_auto(1),
                "iterations": at_least(1),
                "num_samples": at_least(1),
                "num_elites": at_least(1),
                "num_pi_trajs": at_least(0),
                "horizon": at_least(1),
                "min_std": above(0),
                "max_std": at_least(self.min_std),
                "temperature": above(0),
                "log_std_max": above(self.log_std_min),
                "num_bins": at_least(2),
                "vmax": above(self.vmin),
                "dropout": (lambda v: 0 <= v < 1, "in [0, 1)"),
                "simnorm_dim": at_least(1),
                **{k: at_least_or_auto(1) for k in DIM_KEYS},
            },
        )
        if self.model_size not in MODEL_SIZES:
            raise ConfigError(f"model_size must be one of {sorted(MODEL_SIZES)}, got {self.model_size!r}")
        for key in DIM_KEYS:
            if getattr(self, key) == -1:
                setattr(self, key, MODEL_SIZES[self.model_size][key])
        choose("sam.target", self.sam.target, list(SAM_TARGETS))
        choose("episodic", str(self.episodic).lower(), ["auto", "true", "false"])
        choose("suite", self.suite, SUITES)
        if self.sam.rho < 0:
            self.sam.rho = paper_rho(self.task, self.suite)
        if self.rho < RHO_LOOKS_LIKE_A_RADIUS:
            warnings.warn(
                f"rho={self.rho:g} is TD-MPC2's temporal weight rho^t of the rollout's losses (official 0.5), "
                f"not SAM's radius: for SAM set sam.rho={self.rho:g}",
                stacklevel=2,
            )
        if self.buffer_size == -1:
            self.buffer_size = BUFFER_SIZE[task_suite(self.task, self.suite)]
        elif self.buffer_size < 1:
            raise ConfigError(f"buffer_size must be >= 1 or -1 (the suite's), got {self.buffer_size!r}")
        if self.latent_dim % self.simnorm_dim:
            raise ConfigError(f"latent_dim {self.latent_dim} must be a multiple of simnorm_dim {self.simnorm_dim}")
        if self.num_q < 2:
            raise ConfigError(f"num_q must be >= 2 (targets use the min of two heads), got {self.num_q}")
        if self.num_elites > self.num_samples or self.num_pi_trajs >= self.num_samples:
            raise ConfigError(
                f"need num_elites <= num_samples and num_pi_trajs < num_samples, got {self.num_elites}, "
                f"{self.num_pi_trajs}, {self.num_samples}"
            )


def discount_for(episode_length: int, cfg: TDMPC2Config) -> float:
    frac = episode_length / cfg.discount_denom
    return min(max((frac - 1) / frac, cfg.discount_min), cfg.discount_max)
