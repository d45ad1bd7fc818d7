"""TD-MPC2 trained for real on dm_control (and Gymnasium) at tiny sizes: files, determinism, resume.

The tests about the training loop itself (determinism, resume) run on a Gymnasium Pendulum cut
at 50-step episodes (tests/integration/tiny.py). In this module dm_control's episodes are cut at
100 steps (tiny.episodes_cut_at), a fifth of their full length, so its seeding and pretraining
burst are too. One dm_control run with SAM off serves the smoke test and the CLI's eval."""

from __future__ import annotations

import csv
import json
import os
import signal
from collections.abc import Iterator
from contextlib import nullcontext
from pathlib import Path

import pytest
import torch

pytest.importorskip("dm_control")
pytest.importorskip("gymnasium")

from tiny import TINY_SHORT, TINY_TDMPC2, assert_same_run, episodes_cut_at, rows, run_config  # noqa: E402

from flatwm import __version__, cli  # noqa: E402
from flatwm.agents.tdmpc2 import TDMPC2Agent, TDMPC2Config  # noqa: E402
from flatwm.envs import make  # noqa: E402
from flatwm.train import checkpoint  # noqa: E402
from flatwm.train.preempt import Preempted  # noqa: E402
from flatwm.train.run import train  # noqa: E402

DMC_EPISODE = 100
# one episode of seeding, its burst of 100 updates, one more episode with an update per step
TINY = {
    **TINY_TDMPC2,
    "task": "dmc/cartpole-swingup",
    "seed_steps": DMC_EPISODE,
    "steps": 2 * DMC_EPISODE,
    "eval_freq": 2 * DMC_EPISODE,
    "eval_episodes": 1,
    "checkpoint_freq": DMC_EPISODE,
    "threads": 1,
}
# 50 random steps, a burst of 50 updates, 100 more steps each with an update; an evaluation every 50
SHORT = {**TINY_SHORT, "eval_freq": 50, "eval_episodes": 1, "checkpoint_freq": 100, "threads": 1}


def config(run_dir: Path, **overrides: object) -> TDMPC2Config:
    return run_config(TDMPC2Config, TINY, run_dir, **overrides)


def short(run_dir: Path, **overrides: object) -> TDMPC2Config:
    return run_config(TDMPC2Config, SHORT, run_dir, **overrides)


def final_weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return checkpoint.load(run_dir / checkpoint.CHECKPOINT)["agent"]["model"]


@pytest.fixture(scope="module", autouse=True)
def short_dmc_episodes() -> Iterator[None]:
    with episodes_cut_at("dmc", DMC_EPISODE):
        yield


@pytest.fixture(scope="module")
def sam_off_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One finished dm_control run with SAM off: the smoke test's first variant, and the
    checkpoint that the CLI test evaluates (neither writes into it). It acts with the policy
    (mpc=false): planning would be a third of its time, and the MPPI planner is in the training
    loop of every Gymnasium run below (and of tests/integration/test_humanoidbench.py)."""
    return train(config(tmp_path_factory.mktemp("sam_off") / "run", **{"sam.rho": 0.0, "mpc": False}))


# SAM off (on dm_control) and on (the paper's target; on the short Gymnasium task, which also
# covers a gym task's termination head) in the default suite; the other targets and modes, whose
# updates tests/unit/test_tdmpc2_update.py checks against a naive SAM, train here in make test-slow
SAM_VARIANTS = [
    {"sam.rho": 0.0},
    # no evaluation at step 0, and a larger last one
    {"sam.rho": 1e-3, "sam.target": "dynamics", **SHORT, "eval_first": False, "final_eval_episodes": 2},
    *(
        pytest.param(v, marks=pytest.mark.slow)
        for v in (
            {"sam.rho": 1e-3, "sam.target": "dynamics+encoder"},
            {"sam.rho": 1e-3, "sam.target": "reward_value"},
            {"sam.rho": 1e-3, "sam.target": "policy"},
            {"sam.rho": 1e-3, "sam.target": "world_model"},
            {"sam.rho": 1e-3, "sam.target": "dynamics", "sam.mode": "full", "sam.adaptive": True, "sam.every": 2},
        )
    ),
]


def variant_id(v: dict) -> str:
    return "-".join(f"{k}={x}" for k, x in v.items() if k.startswith("sam.")) + ("-gym" if "env_import" in v else "")


@pytest.mark.parametrize("variant", SAM_VARIANTS, ids=variant_id)
def test_smoke_training_writes_every_file(tmp_path: Path, variant: dict, request: pytest.FixtureRequest) -> None:
    if variant == {"sam.rho": 0.0}:
        run_dir = request.getfixturevalue("sam_off_run")
    else:
        # a task that may terminate can end its last episode early: the larger last evaluation is warned about
        warned = (
            pytest.warns(UserWarning, match="can end early") if variant.get("final_eval_episodes") else nullcontext()
        )
        with warned:
            run_dir = train(config(tmp_path / "run", **variant))
    cfg = {**TINY, **variant}
    for name in ("config.json", "meta.json", "eval.csv", "train.csv", "value_error.csv", "checkpoint.pt"):
        assert (run_dir / name).exists(), name
    evals = rows(run_dir / "eval.csv")
    first = 0 if cfg.get("eval_first", True) else cfg["eval_freq"]
    expected = [str(s) for s in range(first, cfg["steps"] + 1, cfg["eval_freq"])]
    assert [r["step"] for r in evals] == expected and len(expected) >= 2
    episodes = [cfg["eval_episodes"]] * (len(expected) - 1) + [cfg.get("final_eval_episodes") or cfg["eval_episodes"]]
    assert [int(r["episodes"]) for r in evals] == episodes
    with (run_dir / "eval.csv").open() as f:  # the evaluation's own wall time, a part of elapsed_time
        timed = [(float(r["eval_seconds"]), float(r["elapsed_time"])) for r in csv.DictReader(f)]
    assert all(0 < seconds <= elapsed for seconds, elapsed in timed)
    assert all(float(r["episode_reward"]) >= 0 or cfg["task"] != TINY["task"] for r in evals)
    assert all(r["seed"] == "1" for r in evals)
    train_rows = rows(run_dir / "train.csv")
    assert train_rows and float(train_rows[-1]["consistency_loss"]) >= 0
    sam_on = variant["sam.rho"] > 0
    assert ("sam/perturbation_norm" in train_rows[-1]) == sam_on
    # episodic=auto: gym tasks may terminate, so they train a termination head; dm_control's do not
    assert ("termination_loss" in train_rows[-1]) == cfg["task"].startswith("gym/")
    values = rows(run_dir / "value_error.csv")
    assert len(values) == sum(episodes) and all(
        abs(float(v["v_hat"]) - float(v["v_mc"])) == pytest.approx(float(v["abs_error"])) for v in values
    )
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["sam"]["rho"] == variant["sam.rho"] and saved["sam"]["target"] == variant.get("sam.target", "dynamics")
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["device"] == "cpu" and meta["packages"]["torch"] and meta["description"]["parameters"]["total"] > 0
    # the code that ran is named by flatwm's own version and the revision, not the installed metadata
    assert "flatwm" not in meta["packages"] and meta["flatwm"] == __version__ and "git_revision" in meta
    state = checkpoint.load(run_dir / checkpoint.CHECKPOINT)
    assert state["loop"]["complete"] and state["loop"]["step"] == cfg["steps"] + 1


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One finished run of the short Gymnasium task: the determinism test's first run and the
    resume test's uninterrupted one (neither writes into it)."""
    return train(short(tmp_path_factory.mktemp("short") / "run"))


def test_same_seed_same_run(tmp_path: Path, short_run: Path) -> None:
    a = short_run
    b = train(short(tmp_path / "b"))
    assert rows(a / "eval.csv") == rows(b / "eval.csv") and rows(a / "train.csv") == rows(b / "train.csv")
    wa, wb = final_weights(a), final_weights(b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    c = train(short(tmp_path / "c", seed=2, steps=1))  # another seed: the first evaluation already differs
    assert rows(c / "eval.csv")[0] != rows(a / "eval.csv")[0]


def test_killed_run_resumes_to_the_same_result(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, short_run: Path, capsys: pytest.CaptureFixture
) -> None:
    # checkpoints at steps 100 and 150 (the end); the burst of 50 updates comes at step 50, so
    # the run is cut with a trained agent and optimiser to restore, not only the replay
    whole = short_run

    calls = {"n": 0}
    original = TDMPC2Agent.update

    def dies(self: TDMPC2Agent, batch: dict) -> dict:
        calls["n"] += 1
        if calls["n"] == 120:  # step 120: after the checkpoint at step 100 and its evaluation
            raise KeyboardInterrupt("killed")
        return original(self, batch)

    monkeypatch.setattr(TDMPC2Agent, "update", dies)
    with pytest.raises(KeyboardInterrupt):
        train(short(tmp_path / "cut", keep_checkpoints=[60]))
    monkeypatch.setattr(TDMPC2Agent, "update", original)
    cut = tmp_path / "cut"
    assert checkpoint.load(cut / checkpoint.CHECKPOINT)["loop"]["step"] == 100
    assert [r["step"] for r in rows(cut / "eval.csv")] == ["0", "50", "100"]  # written after the checkpoint
    # a kept copy is written at the first episode boundary at or after its step (episodes end every 50)
    assert checkpoint.load(cut / "checkpoint_60.pt")["loop"]["step"] == 100

    with pytest.raises(FileExistsError, match="resume=true"):
        train(short(cut))
    # keep_checkpoints may change on resume: a copy already kept stays, one not yet reached is kept later;
    # and keeping copies changes nothing the run computes (the results below equal the whole run's)
    kept = (cut / "checkpoint_60.pt").read_bytes()
    capsys.readouterr()
    train(short(cut, resume=True, keep_checkpoints=[60, 80, 120]))
    assert (cut / "checkpoint_60.pt").read_bytes() == kept
    assert checkpoint.load(cut / "checkpoint_120.pt")["loop"]["step"] == 150
    # 80 was behind the resumed run (step 100): a copy now would hold a later step, so none is kept
    assert not (cut / "checkpoint_80.pt").exists()
    assert "keep_checkpoints [80]: the run had passed them when it resumed (step 100)" in capsys.readouterr().err
    assert_same_run(cut, whole, ("model",))
    with pytest.raises(ValueError, match="differs from the checkpoint"):
        train(short(cut, resume=True, lr=1e-3))

    # a kept copy is diagnosed on its own, into its own file
    from flatwm.diagnostics.run import diagnose_run, find_runs

    assert find_runs(tmp_path, "checkpoint_60.pt") == [cut]
    r = diagnose_run(
        cut, k=1, max_iter=3, theorem_episodes=0, spread_batches=1, checkpoint_name="checkpoint_60.pt",
        open_loop=4, open_loop_windows=10**6,
    )  # fmt: skip
    saved = json.loads((cut / "diagnostics_60.json").read_text())
    assert saved["checkpoint"] == "checkpoint_60.pt" and saved["step"] == 100 == r["step"]
    # the open-loop errors on every window of the replay, against the model's verbs by hand
    from flatwm.config import from_dict
    from flatwm.train.run import setup

    state = checkpoint.load(cut / "checkpoint_60.pt")
    _, agent, _ = setup(from_dict(TDMPC2Config, {**state["config"], "device": "cpu"}))
    agent.load_state_dict(state["agent"])
    agent.model.eval()
    errors: list[list[float]] = [[] for _ in range(4)]
    with torch.no_grad():
        for ep in state["buffer"]["episodes"]:  # entry t holds obs_t and the action and reward that led to it
            for t in range(ep["obs"].shape[0] - 4):
                z = agent.model.encode(ep["obs"][t])
                for k in range(4):
                    z = agent.model.next(z, ep["action"][t + k + 1])
                    errors[k].append(float(((z - agent.model.encode(ep["obs"][t + k + 1])) ** 2).mean()))
    loop = saved["splits"]["train"]["open_loop"]
    assert loop["windows"] == len(errors[0]) == 50 + 1 - 4  # one episode filed by step 100: 51 entries
    assert loop["latent"] == pytest.approx([sum(e) / len(e) for e in errors], rel=1e-5)
    assert not (cut / "diagnostics.json").exists()
    assert cli.main(["diagnose", str(cut), "--checkpoint", "../checkpoint.pt"]) == 2


def test_the_value_error_along_an_episode_is_each_states_value_against_its_return(sam_off_run: Path) -> None:
    from flatwm.config import from_dict
    from flatwm.diagnostics.heldout import VALUE_TAIL
    from flatwm.train.loop import evaluate
    from flatwm.train.run import setup
    from flatwm.train.seeding import set_seed

    state = checkpoint.load(sam_off_run / checkpoint.CHECKPOINT)
    with episodes_cut_at("dmc", DMC_EPISODE):  # gamma 0.95 there: the last 58 starts' returns are cut short
        env, agent, _ = setup(from_dict(TDMPC2Config, {**state["config"], "device": "cpu"}))
        agent.load_state_dict(state["agent"])
        agent.model.eval()
        set_seed(0)
        episodes: list = []
        summary, values = evaluate(agent, env, 2, agent.discount, record=episodes)
        env.close()
    errors = []
    for ep, row in zip(episodes, values):
        rewards = ep["reward"][1:].double().tolist()
        T, gamma = len(rewards), agent.discount
        starts = [t for t in range(T) if gamma ** (T - t) <= VALUE_TAIL]  # dm_control never terminates
        assert row["states"] == len(starts) > 0
        mine = [
            agent.value_estimate(ep["obs"][t]) - sum(gamma**i * r for i, r in enumerate(rewards[t:])) for t in starts
        ]
        assert row["bias_states"] == pytest.approx(sum(mine) / len(mine), rel=1e-4, abs=1e-6)
        errors += mine
    bias = sum(errors) / len(errors)
    assert summary["value_states"] == len(errors)
    assert summary["value_bias_states"] == pytest.approx(bias, rel=1e-4, abs=1e-6)
    assert summary["value_mae_states"] == pytest.approx(sum(map(abs, errors)) / len(errors), rel=1e-4)
    assert summary["value_centred_mae_states"] == pytest.approx(
        sum(abs(e - bias) for e in errors) / len(errors), rel=1e-4
    )
    before = torch.random.get_rng_state()
    agent.value_estimates(episodes[0]["obs"][:7])
    assert torch.equal(torch.random.get_rng_state(), before)  # valuing leaves the run's draws alone


def _signal_at_update(monkeypatch: pytest.MonkeyPatch, call: int, sig: int = signal.SIGTERM) -> None:
    """The scheduler's signal, delivered to this process during the ``call``-th update."""
    calls = {"n": 0}
    original = TDMPC2Agent.update

    def signalled(self: TDMPC2Agent, batch: dict) -> dict:
        calls["n"] += 1
        if calls["n"] == call:
            os.kill(os.getpid(), sig)
        return original(self, batch)

    monkeypatch.setattr(TDMPC2Agent, "update", signalled)


@pytest.mark.parametrize("task", ["dmc/cartpole-swingup", "dmc/walker-walk"])  # integrators RK4 and Euler
def test_preempted_mid_episode_on_dmc_resumes_to_the_same_result(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, task: str
) -> None:
    """SIGTERM in the middle of an episode: a checkpoint at that very step, with the simulation's
    state; the resumed run ends as the uninterrupted one, weights and logs. With save_buffer=false
    too: a preemption's checkpoint keeps the replay, or it could not be resumed."""
    keys = {"sam.rho": 0.0, "mpc": False, "task": task, "save_buffer": False}
    whole = train(config(tmp_path / "whole", **keys))
    # the burst of 100 updates at step 100, then one per step: update 130 is at step 130, mid-episode
    _signal_at_update(monkeypatch, 130)
    with pytest.raises(Preempted, match=r"preempted by SIGTERM at step 131; checkpoint .* resume=true"):
        train(config(tmp_path / "cut", **keys))
    monkeypatch.undo()
    cut = tmp_path / "cut"
    saved = checkpoint.load(cut / checkpoint.CHECKPOINT)
    assert saved["loop"]["step"] == 131 and saved["loop"]["mid_episode"] and saved["env_snapshot"] is not None
    record = json.loads((cut / "preempted.json").read_text())
    assert record["signal"] == "SIGTERM" and record["step"] == 131 and record["mid_episode"]
    train(config(cut, **keys, resume=True))
    assert_same_run(cut, whole, ("model",))


def test_preempted_during_an_evaluation_resumes_to_the_same_result(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SIGTERM while MPPI evaluation episodes run (they can outlast a scheduler's grace): the
    evaluation is abandoned, the run checkpoints with it still due, and the resumed run evaluates
    from the same random state, so it ends as the uninterrupted one, logs and weights."""
    keys = {"sam.rho": 0.0, "eval_freq": DMC_EPISODE}  # planning: evaluation draws MPPI's samples
    whole = train(config(tmp_path / "whole", **keys))
    calls = {"n": 0}
    original = TDMPC2Agent.act

    def signalled(self: TDMPC2Agent, obs: torch.Tensor, t0: bool = False, eval_mode: bool = False) -> torch.Tensor:
        calls["n"] += eval_mode
        if eval_mode and calls["n"] == DMC_EPISODE + 30:  # the 30th decision of the evaluation at step 100
            os.kill(os.getpid(), signal.SIGTERM)
        return original(self, obs, t0=t0, eval_mode=eval_mode)

    monkeypatch.setattr(TDMPC2Agent, "act", signalled)
    with pytest.raises(Preempted, match="preempted by SIGTERM at step 100"):
        train(config(tmp_path / "cut", **keys))
    monkeypatch.undo()
    cut = tmp_path / "cut"
    saved = checkpoint.load(cut / checkpoint.CHECKPOINT)
    assert saved["loop"]["eval_next"] and not saved["loop"]["mid_episode"]
    assert [r["step"] for r in rows(cut / "eval.csv")] == ["0"]  # the abandoned evaluation logged nothing
    train(config(cut, **keys, resume=True))
    assert_same_run(cut, whole, ("model",))


def test_preempted_on_a_gym_task_checkpoints_at_the_episode_end(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, short_run: Path
) -> None:
    """A Gymnasium environment cannot save the middle of an episode: the run stops at the end of
    the current one (SIGUSR1, the default extra signal), and resumes to the same result."""
    _signal_at_update(monkeypatch, 60, signal.SIGUSR1)  # burst at step 50, then update 60 at step 60
    with pytest.raises(Preempted, match="preempted by SIGUSR1 at step 100"):
        train(short(tmp_path / "cut"))
    monkeypatch.undo()
    cut = tmp_path / "cut"
    assert not checkpoint.load(cut / checkpoint.CHECKPOINT)["loop"]["mid_episode"]
    train(short(cut, resume=True))
    assert_same_run(cut, short_run, ("model",))


def test_a_preempt_signal_that_cannot_be_caught_is_refused() -> None:
    from flatwm.config import ConfigError

    with pytest.raises(ConfigError, match="preempt_signal must name signals a process can catch .* got 'SIGKILL'"):
        config(Path("unused"), preempt_signal="SIGKILL")
    with pytest.raises(ConfigError, match="got 'SIGNOPE'"):
        config(Path("unused"), preempt_signal="USR2,SIGNOPE")


def test_dmc_environment_generator_round_trips() -> None:
    """What a resumed dm_control run restores of its environment (the resume test runs on Gymnasium):
    the task's generator, so the resets after a restore repeat those after the save."""
    env = make("dmc/cartpole-swingup", 3)
    env.reset()
    for _ in range(5):
        env.step(torch.zeros(env.action_dim))
    state = env.rng_state()
    after = [env.reset() for _ in range(2)]
    env.set_rng_state(state)
    again = [env.reset() for _ in range(2)]
    assert all(torch.equal(x, y) for x, y in zip(after, again)) and not torch.equal(after[0], after[1])
    env.close()


def test_cli_describe_eval_and_errors(sam_off_run: Path, capsys: pytest.CaptureFixture) -> None:
    # in this process: `python -m flatwm` itself is run as a subprocess by test_cli_and_example.py
    def flatwm(*args: str) -> tuple[int, str, str]:
        code = cli.main(list(args))
        out, err = capsys.readouterr()
        return code, out, err

    code, out, err = flatwm("describe", "agent=tdmpc2", "task=dmc/dog-run", "model_size=5")
    assert code == 0, err
    described = json.loads(out)
    assert (described["obs_dim"], described["action_dim"]) == (223, 38)
    assert described["parameters"]["total"] == 5_159_082 and described["mppi_iterations"] == 8

    run_dir = sam_off_run
    code, out, err = flatwm("eval", f"checkpoint={run_dir}", "eval_episodes=1")
    assert code == 0, err
    result = json.loads(out)
    assert result["step"] == TINY["steps"] + 1 and len(result["value_error"]) == 1
    assert result["episode_length"] == DMC_EPISODE

    for args, message in (
        (("train", "task=dmc/dog-rn"), "did you mean dmc/dog-run"),
        (("train", "agent=tdmpc3"), "unknown agent 'tdmpc3'"),
        (("train", "sam.target=encoder"), "sam.target must be one of"),
        (("eval",), "needs checkpoint=PATH"),
        (("train", f"run_dir={run_dir}", *[f"{k}={v}" for k, v in TINY.items()]), "already holds a run"),
    ):
        code, _, err = flatwm(*args)
        assert code == 2 and message in err, (args, err)
    assert checkpoint.load(run_dir / checkpoint.CHECKPOINT)["loop"]["complete"]  # nothing lost


def test_gym_task_needs_a_box_action_space() -> None:
    with pytest.raises(ValueError, match=r"gym/CartPole-v1 has a Discrete action space"):
        make("gym/CartPole-v1", 0)
