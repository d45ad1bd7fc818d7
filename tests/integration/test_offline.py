"""flatwm collect and flatwm offline on a real task: datasets, a run's logs, resume, the sweep engine."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch
from tiny import TINY_TDMPC2, episodes_cut_at

from flatwm.buffers import datasets
from flatwm.cli import main
from flatwm.config import build
from flatwm.train.collect import RANDOM, collect, partial_path
from flatwm.train.offline import FINAL, LOG, OfflineConfig, OfflineTrainer, train_offline
from flatwm.train.preempt import Preempted

TASK = "dmc/cartpole-swingup"
# the tiny TD-MPC2 without the online loop's keys, and measurements shrunk to match
TINY = {k: v for k, v in TINY_TDMPC2.items() if k not in ("seed_steps", "steps")}
MEASURE = {
    "updates": 6,
    "log_freq": 3,
    "open_loop": 4,
    "metric_windows": 64,
    "curvature_windows": 32,
    "lanczos_iter": 4,
    "r1_steps": 2,
    "r1_radii": [1e-2],
    "threads": 1,
    "heldout_episodes": 1,
}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("datasets")
    collect(TASK, datasets.dataset_path(folder, TASK, "random"), 3, seed=0)
    return folder


def offline_cfg(data_dir: Path, run_dir: Path, **extra: object) -> OfflineConfig:
    return build(
        OfflineConfig, {**TINY, **MEASURE, "task": TASK, "data_dir": str(data_dir), "run_dir": str(run_dir), **extra}
    )


def test_a_random_dataset_is_seeded_whole_episodes_and_is_never_overwritten(data_dir: Path, tmp_path: Path) -> None:
    path = datasets.dataset_path(data_dir, TASK, "random")
    first = datasets.load(path, TASK)
    again = collect(TASK, tmp_path / "again.pt", 3, seed=0)
    assert len(first["episodes"]) == 3 and first["behaviour"] == RANDOM and first["seed"] == 0
    for a, b in zip(first["episodes"], again["episodes"]):
        assert a["obs"].shape == (501, 5) and torch.isnan(a["action"][0]).all()
        for key in ("obs", "action", "reward", "terminated"):
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, equal_nan=True)
    before = path.read_bytes()
    assert main(["collect", f"task={TASK}", f"data_dir={data_dir}", "episodes=1", "progress=false"]) == 2
    assert path.read_bytes() == before
    with pytest.raises(
        ValueError, match="holds a dataset of task='dmc/cartpole-swingup', not of task='dmc/walker-run'"
    ):
        datasets.load(path, "dmc/walker-run")


def test_an_offline_run_measures_both_splits_and_resumes_bit_for_bit(data_dir: Path, tmp_path: Path) -> None:
    whole = train_offline(offline_cfg(data_dir, tmp_path / "whole"))
    rows = list(csv.DictReader((whole / LOG).open()))
    assert [int(r["update"]) for r in rows] == [0, 3, 6]
    final = json.loads((whole / FINAL).read_text())
    assert final["train_episodes"] == 2 and final["heldout_episodes"] == 1 and final["updates"] == 6
    last = final["last"]
    for split in ("train", "heldout"):
        for key in ("consistency", "latent_1", "latent_4", "reward_4", "value_mae", "value_centred_mae", "lambda_max"):
            assert float(last[f"{split}_{key}"]) >= 0, (split, key)
        assert float(last[f"{split}_r1_0.01"]) >= 0
        # Lanczos's convergence is kept beside its value: the residual bound and the products it took
        assert 1 <= int(float(last[f"{split}_lanczos_iter"])) <= 40 and float(last[f"{split}_lanczos_residual"]) >= 0
    assert float(last["gap_latent_4"]) == pytest.approx(float(last["heldout_latent_4"]) - float(last["train_latent_4"]))
    assert float(rows[-1]["heldout_latent_1"]) < float(rows[0]["heldout_latent_1"])  # six updates already help

    class Stop:  # interrupts after the 4th update: the checkpoint is the one at update 3
        n = 0

        def update(self, _: int) -> None:
            self.n += 1
            if self.n == 4:
                raise KeyboardInterrupt

    cut_cfg = offline_cfg(data_dir, tmp_path / "cut")
    trainer = OfflineTrainer(cut_cfg, tmp_path / "cut")
    (tmp_path / "cut").mkdir()
    with pytest.raises(KeyboardInterrupt):
        trainer.train(Stop())
    (tmp_path / "cut" / "config.json").write_text(json.dumps(json.loads((whole / "config.json").read_text())))
    cut = train_offline(offline_cfg(data_dir, tmp_path / "cut", resume=True))
    resumed = list(csv.DictReader((cut / LOG).open()))
    timing = ("update_seconds",)
    assert [{k: v for k, v in r.items() if k not in timing} for r in resumed] == [
        {k: v for k, v in r.items() if k not in timing} for r in rows
    ]
    a = torch.load(whole / "checkpoint.pt", weights_only=False)["agent"]["model"]
    b = torch.load(cut / "checkpoint.pt", weights_only=False)["agent"]["model"]
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)


def test_a_planner_dataset_from_an_offline_runs_checkpoint_and_its_resume(data_dir: Path, tmp_path: Path) -> None:
    run = train_offline(offline_cfg(data_dir, tmp_path / "run", updates=3))
    how = {"seed": 1, "behaviour": "planner", "source": str(run), "random_prob": 0.9}
    whole = collect(TASK, tmp_path / "whole.pt", 2, **how)
    assert "MPPI" in whole["behaviour"] and "probability 0.9" in whole["behaviour"]
    with pytest.raises(ValueError, match="holds no episode replay"):
        collect(TASK, tmp_path / "replay.pt", 1, behaviour="replay", source=str(run))
    with pytest.raises(ValueError, match="was trained on task='dmc/cartpole-swingup', not on task='dmc/walker-run'"):
        collect("dmc/walker-run", tmp_path / "w.pt", 1, behaviour="planner", source=str(run))

    class Stop:  # early in the second episode (500 steps each)
        n = 0

        def __call__(self) -> None:
            self.n += 1
            if self.n == 600:
                raise KeyboardInterrupt

    path = tmp_path / "cut.pt"
    with pytest.raises(KeyboardInterrupt):
        collect(TASK, path, 2, tick=Stop(), **how)
    partial = partial_path(path)
    assert not path.exists() and len(torch.load(partial, weights_only=False)["episodes"]) == 1
    with pytest.raises(ValueError, match="collected with seed=1, not seed=3: run with its settings"):
        collect(TASK, path, 2, **{**how, "seed": 3})
    assert len(torch.load(partial, weights_only=False)["episodes"]) == 1  # the refusal kept it
    torch.manual_seed(12345)  # the generators' states come from the partial file, not from here
    cut = collect(TASK, path, 2, **{**how, "source": str(run / ".." / run.name)})
    assert not partial.exists()
    # the same episodes as uninterrupted: seeded, and resumed exactly (the planner acts in both)
    for a, b in zip(whole["episodes"], cut["episodes"], strict=True):
        assert not torch.isnan(a["action"][1:]).any()
        for key in ("obs", "action", "reward", "terminated"):
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, equal_nan=True)


def test_the_sweep_engine_runs_an_offline_grid_and_counts_a_run_with_its_results_as_complete(
    data_dir: Path, tmp_path: Path
) -> None:
    from flatwm.experiments.local import examine, run_local
    from flatwm.experiments.spec import expand

    spec = {
        "name": "off",
        "command": "offline",
        "tasks": [TASK],
        "seeds": [1],
        "grid": {"sam.rho": [0.0, 1e-2]},
        "overrides": {**TINY, **MEASURE, "updates": 3, "data_dir": str(data_dir)},
    }
    runs = expand(spec, tmp_path)
    assert [r.budget() for r in runs] == [3, 3] and all(r.command == "offline" for r in runs)
    outcomes = run_local(runs, threads_per_run=1, workers=1)
    assert [o.status for o in outcomes] == ["complete", "complete"], [o.error for o in outcomes]
    for r in runs:  # a committed study keeps its results, not its checkpoints
        (r.run_dir / "checkpoint.pt").unlink()
        assert examine(r.run_dir)[0] == "complete"
    sharpened = json.loads((runs[1].run_dir / FINAL).read_text())
    assert sharpened["sam"]["rho"] == 1e-2 and float(sharpened["last"]["fit_sam/perturbation_norm"]) > 0
    with pytest.raises(ValueError, match="command must be one of train, offline, got 'ofline'"):
        expand({**spec, "command": "ofline"}, tmp_path)


def test_a_spec_that_continues_another_goes_on_from_its_checkpoints_as_one_longer_run(
    data_dir: Path, tmp_path: Path
) -> None:
    from flatwm.experiments.local import run_local, state_of
    from flatwm.experiments.spec import expand

    base = {"command": "offline", "tasks": [TASK], "seeds": [1], "grid": {"sam.rho": [1e-2]}}
    settings = {**TINY, **MEASURE, "data_dir": str(data_dir)}
    (short,) = expand({**base, "name": "short", "overrides": {**settings, "updates": 3}}, tmp_path)
    (fresh,) = expand({**base, "name": "fresh", "overrides": {**settings, "updates": 6}}, tmp_path)
    (longer,) = expand(
        {**base, "name": "longer", "continues": "short", "overrides": {**settings, "updates": 6}}, tmp_path
    )
    assert [o.status for o in run_local([short, fresh], threads_per_run=1, workers=1)] == ["complete"] * 2
    assert state_of(longer)[0] == "new" and longer.continues == short.run_dir.parent
    assert run_local([longer], threads_per_run=1, workers=1)[0].status == "complete"

    def rows(run_dir: Path) -> list[dict[str, str]]:
        return list(csv.DictReader((run_dir / LOG).open()))

    went_on, whole, first = rows(longer.run_dir), rows(fresh.run_dir), rows(short.run_dir)
    assert [int(r["update"]) for r in went_on] == [0, 3, 6]
    for a, b in zip(went_on, whole):  # one run of 6 updates; it also kept the curvature measured at 3
        assert {k: a[k] for k, v in b.items() if v and k != "update_seconds"} == {
            k: v for k, v in b.items() if v and k != "update_seconds"
        }
    assert went_on[1]["train_lambda_max"] == first[1]["train_lambda_max"] != ""
    a = torch.load(longer.run_dir / "checkpoint.pt", weights_only=False)["agent"]["model"]
    b = torch.load(fresh.run_dir / "checkpoint.pt", weights_only=False)["agent"]["model"]
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    meta = json.loads((longer.run_dir / "meta.json").read_text())
    assert meta["continues"] == str(short.run_dir) and meta["extended"][0]["from_update"] == 3
    assert json.loads((longer.run_dir / "config.json").read_text())["updates"] == 6
    assert json.loads((longer.run_dir / FINAL).read_text())["updates"] == 6
    assert rows(short.run_dir) == first  # the run it started from is untouched

    # a resumed run may raise its budget, nothing else
    with pytest.raises(ValueError, match="updates=2 is below the 6 updates the checkpoint has made"):
        train_offline(offline_cfg(data_dir, longer.run_dir, **{"sam.rho": 1e-2, "updates": 2, "resume": True}))
    with pytest.raises(ValueError, match="differs from the checkpoint's: {'lr'"):
        train_offline(offline_cfg(data_dir, longer.run_dir, **{"sam.rho": 1e-2, "lr": 1e-3, "resume": True}))
    # a run that died before its first checkpoint starts again under resume=true (the config
    # is compared with OfflineConfig.defaults(), which OfflineConfig() alone would refuse)
    from flatwm.train.run import plan_start

    died = tmp_path / "died"
    died.mkdir()
    (died / "config.json").write_text((short.run_dir / "config.json").read_text())
    assert plan_start(offline_cfg(data_dir, died, **{"sam.rho": 1e-2, "updates": 3, "resume": True}), died) == "restart"
    # a spec whose runs match none of the one it continues: the run fails, saying so
    (other,) = expand(
        {**base, "name": "other", "continues": "short", "overrides": {**settings, "updates": 6, "lr": 1e-3}}, tmp_path
    )
    outcome = run_local([other], threads_per_run=1, workers=1)[0]
    assert outcome.status == "failed" and "no run there has its config with updates <= 6" in outcome.error
    with pytest.raises(ValueError, match="continues: applies to offline specs"):
        expand({**base, "command": "train", "name": "t", "continues": "short", "overrides": {}}, tmp_path)


@pytest.mark.slow  # an online run first; the default suite covers collect's other behaviours
def test_a_replay_dataset_holds_an_online_runs_episodes_in_the_order_stored(tmp_path: Path) -> None:
    from flatwm.agents.tdmpc2 import TDMPC2Config
    from flatwm.train import checkpoint
    from flatwm.train.run import train

    online = {**TINY_TDMPC2, "task": TASK, "run_dir": str(tmp_path / "online"), "threads": 1}
    with episodes_cut_at("dmc", 100):  # two episodes: one of seeding, one planned
        run = train(build(TDMPC2Config, {**online, "seed_steps": 100, "steps": 200, "eval_freq": 200}))
        data = collect(TASK, tmp_path / "replay.pt", 1, behaviour="replay", source=str(run))
    stored = checkpoint.load(run / checkpoint.CHECKPOINT)["buffer"]["episodes"]
    assert len(data["episodes"]) == len(stored) >= 1 and "replay of the TD-MPC2 run" in data["behaviour"]
    for a, b in zip(data["episodes"], stored):
        torch.testing.assert_close(a["obs"], b["obs"], rtol=0, atol=0)
    offline = train_offline(offline_cfg(tmp_path, tmp_path / "off", dataset=str(tmp_path / "replay.pt"), updates=3))
    assert json.loads((offline / FINAL).read_text())["behaviour"] == data["behaviour"]


def test_a_truncated_dataset_is_refused_naming_the_file(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from flatwm.buffers.datasets import load

    whole = collect(TASK, tmp_path / "whole.pt", 1, seed=0)
    assert whole["episodes"]
    cut = tmp_path / "cut.pt"
    cut.write_bytes((tmp_path / "whole.pt").read_bytes()[:2000])  # a copy cut off mid-file
    with pytest.raises(ValueError, match=rf"^{cut} is not a readable dataset \(truncated or not a torch file: "):
        load(cut)
    (tmp_path / "text.pt").write_text("not a dataset")
    with pytest.raises(ValueError, match="text.pt is not a readable dataset"):
        load(tmp_path / "text.pt")
    code = main(["offline", f"task={TASK}", f"dataset={cut}", f"run_dir={tmp_path / 'run'}", "updates=1"])
    assert code == 2 and f"{cut} is not a readable dataset" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_sigterm_checkpoints_between_two_updates_and_the_resume_is_exact(data_dir: Path, tmp_path: Path) -> None:
    """A scheduler's SIGTERM in the middle of the updates: a checkpoint after the update in
    progress (update 4, between the log rows of 3 and 6), exit code 75 from the CLI, and a resume
    that ends as the uninterrupted run, its rows' means over the updates included."""
    import os
    import signal

    from flatwm.train.preempt import PREEMPTED_EXIT

    whole = train_offline(offline_cfg(data_dir, tmp_path / "whole"))

    class Signal:  # the bar's tick after each update: SIGTERM to this process after the 4th
        n = 0

        def update(self, _: int) -> None:
            self.n += 1
            if self.n == 4:
                os.kill(os.getpid(), signal.SIGTERM)

    cut_dir = tmp_path / "cut"
    cut_dir.mkdir()
    trainer = OfflineTrainer(offline_cfg(data_dir, cut_dir), cut_dir)
    with pytest.raises(Preempted, match="preempted by SIGTERM at update 4"):
        trainer.train(Signal())
    assert torch.load(cut_dir / "checkpoint.pt", weights_only=False)["loop"]["update"] == 4
    assert json.loads((cut_dir / "preempted.json").read_text())["step"] == 4
    (cut_dir / "config.json").write_text((whole / "config.json").read_text())
    cut = train_offline(offline_cfg(data_dir, cut_dir, resume=True))
    timing = ("update_seconds",)
    strip = [{k: v for k, v in r.items() if k not in timing} for r in csv.DictReader((cut / LOG).open())]
    assert strip == [{k: v for k, v in r.items() if k not in timing} for r in csv.DictReader((whole / LOG).open())]
    a = torch.load(whole / "checkpoint.pt", weights_only=False)["agent"]["model"]
    b = torch.load(cut / "checkpoint.pt", weights_only=False)["agent"]["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert PREEMPTED_EXIT == 75


def test_sigterm_stops_a_collection_keeping_its_whole_episodes(tmp_path: Path) -> None:
    """SIGTERM during the second episode: the first is in the partial file, the command says so
    and exits 75, and the same command ends with the dataset an uninterrupted one writes."""
    import os
    import signal

    from flatwm.train.preempt import PREEMPTED_EXIT

    whole = collect(TASK, tmp_path / "whole" / "random.pt", 2, seed=0)
    calls = {"n": 0}

    def tick(_: int = 1) -> None:
        calls["n"] += 1
        if calls["n"] == 600:  # early in the second episode
            os.kill(os.getpid(), signal.SIGTERM)

    path = tmp_path / "cut" / "random.pt"
    with pytest.raises(Preempted, match="preempted by SIGTERM at whole episode 1"):
        collect(TASK, path, 2, seed=0, tick=tick)
    assert partial_path(path).exists() and not path.exists()
    args = ["collect", f"task={TASK}", "episodes=2", f"data_dir={tmp_path / 'cli'}", "progress=false"]
    assert PREEMPTED_EXIT == 75 and main(args) == 0  # the CLI's own run, uninterrupted
    again = collect(TASK, path, 2, seed=0)
    for a, b in zip(whole["episodes"], again["episodes"]):
        for key in ("obs", "action", "reward", "terminated"):
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, equal_nan=True)
