"""What a sweep must not do: start a locked run, delete a file it cannot read, clear a run kept without
its checkpoint, write outside --out."""

from __future__ import annotations

import fcntl
import json
import os
import re
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from flatwm.cli import main
from flatwm.config import ConfigError
from flatwm.experiments import expand, load_spec
from flatwm.experiments.local import examine, run_local, summary
from flatwm.train.lock import LOCK, run_lock_held
from flatwm.train.run import plan_start

SPEC = {
    "name": "guards",
    "agent": "tdmpc2",
    "tasks": ["dmc/cartpole-swingup"],
    "seeds": [1],
    "variants": [{"name": "base", "overrides": {"sam.rho": 0.0}}],
    "overrides": {"steps": 1000, "seed_steps": 500, "progress": False},
}


def snapshot(root: Path) -> dict[str, tuple[int, bytes]]:
    """Every file below ``root`` with its mtime and bytes: a dry run must leave it all as it was."""
    return {str(p): (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(root.rglob("*")) if p.is_file()}


@contextmanager
def held_lock(run_dir: Path) -> Iterator[None]:
    """The lock a training process holds on its run directory, taken here as another writer would."""
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir / LOCK, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        yield
    finally:
        os.close(fd)


def write_spec(path: Path, spec: dict) -> Path:
    path.write_text(json.dumps(spec))  # JSON is YAML
    return path


def test_a_run_whose_lock_is_held_is_never_started(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (run,) = expand(SPEC, tmp_path)
    assert not run_lock_held(run.run_dir) and examine(run.run_dir)[0] == "new"
    with held_lock(run.run_dir):
        assert run_lock_held(run.run_dir)
        before = snapshot(run.run_dir)
        (outcome,) = run_local([run], workers=1, threads_per_run=1)
        assert outcome.status == "locked" and LOCK in outcome.error
        assert snapshot(run.run_dir) == before  # nothing trained, nothing written into the run
        assert json.loads((tmp_path / "guards" / "status.json").read_text())[0]["status"] == "locked"
        assert summary([outcome])[1] == 1
        spec = write_spec(tmp_path / "guards.json", SPEC)
        assert main(["sweep", str(spec), "--dry-run", "--out", str(tmp_path)]) == 0
        assert " locked " in capsys.readouterr().out
    assert not run_lock_held(run.run_dir)  # the OS dropped it with the descriptor: no stale lock
    assert examine(run.run_dir)[0] == "new"


@pytest.mark.parametrize("content", [b"", b"not a checkpoint", b"PK\x03\x04torn"])
def test_an_unreadable_checkpoint_is_reported_and_kept(
    tmp_path: Path, capsys: pytest.CaptureFixture, content: bytes
) -> None:
    (run,) = expand(SPEC, tmp_path)
    run.run_dir.mkdir(parents=True)
    (run.run_dir / "checkpoint.pt").write_bytes(content)
    (run.run_dir / "eval.csv").write_text("step,episode_reward\n0,1.0\n")
    spec = write_spec(tmp_path / "guards.json", SPEC)
    before = snapshot(tmp_path)
    assert main(["sweep", str(spec), "--dry-run", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert " unreadable " in out and f"unreadable checkpoint {run.run_dir / 'checkpoint.pt'}" in out
    assert snapshot(tmp_path) == before  # the dry run wrote and deleted nothing at all

    (outcome,) = run_local([run], workers=1, threads_per_run=1)
    assert outcome.status == "attention" and "kept" in outcome.error
    assert (run.run_dir / "checkpoint.pt").read_bytes() == content
    assert sorted(p.name for p in run.run_dir.iterdir()) == ["checkpoint.pt", "eval.csv"]  # no failure.txt either
    status = json.loads((tmp_path / "guards" / "status.json").read_text())
    assert status[0]["status"] == "attention" and "unreadable checkpoint" in status[0]["error"]
    line, code = summary([outcome])
    assert code == 1 and "1 need attention" in line


def test_names_that_would_leave_out_are_refused(tmp_path: Path) -> None:
    out = tmp_path / "out"
    for bad in ("../../x", "..", "a/b"):
        with pytest.raises(ConfigError, match="not a plain directory name"):
            expand({**SPEC, "name": bad}, out)
        with pytest.raises(ConfigError, match="variant name .*not a plain directory name"):
            expand({**SPEC, "variants": [{"name": bad, "overrides": {}}]}, out)
    with pytest.raises(ConfigError, match="grid point .*not a plain directory name"):
        expand({**SPEC, "grid": {"exp_name": ["../../up"]}}, out)
    for r in expand({**SPEC, "grid": {"exp_name": ["fine"]}}, out):
        assert r.run_dir.resolve().is_relative_to(out.resolve())
    spec = write_spec(tmp_path / "escape.json", {**SPEC, "name": "../../escape"})
    assert main(["sweep", str(spec), "--out", str(out)]) == 2
    assert not (tmp_path.parent / "escape").exists() and not out.exists()


def test_a_yaml_syntax_error_is_one_line_naming_file_and_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    spec = tmp_path / "broken.yaml"
    spec.write_text("name: broken\ntasks: [dmc/cartpole-swingup\nseeds: [1]\n")
    with pytest.raises(ConfigError, match=rf"^{spec}:\d+: the sweep spec is not valid YAML"):
        load_spec(spec)
    assert main(["sweep", str(spec), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{spec}:" in err


def test_a_dry_run_refuses_unknown_suites_and_tasks_naming_the_valid_ones(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    pytest.importorskip("dm_control")
    spec = write_spec(tmp_path / "typo.json", {**SPEC, "tasks": ["dmc/cartpole-swingupp"]})
    assert main(["sweep", str(spec), "--dry-run", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "unknown task 'dmc/cartpole-swingupp'" in err and "dmc/cartpole-swingup" in err
    assert "dmc tasks: " in err and "walker-walk" in err  # the valid names, listed
    spec = write_spec(tmp_path / "suite.json", {**SPEC, "tasks": ["dcm/cartpole-swingup"]})
    assert main(["sweep", str(spec), "--dry-run", "--out", str(tmp_path / "out")]) == 2
    assert "unknown suite 'dcm'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"tasks": [5]}, "tasks are names such as dmc/walker-walk, got 5"),
        ({"variants": [{"name": "a", "overrides": [1, 2]}]}, r"each variant is \{name: ..., overrides"),
        ({"overrides": ["steps", 10]}, "'overrides' must be a mapping of key: value"),
        ({"grid": ["model_size", 1]}, "'grid' must be a mapping of key: value"),
        ({"seeds": ["abc"]}, "bad value for 'seed': 'abc' is not an int"),
        ({"overrides": {"exp_name": "${nope}"}}, "Interpolation key 'nope' not found"),
    ],
)
def test_a_misshapen_spec_is_one_line_naming_what_is_expected(
    tmp_path: Path, capsys: pytest.CaptureFixture, change: dict, message: str
) -> None:
    spec = write_spec(tmp_path / "bad.json", {**SPEC, **change})
    assert main(["sweep", str(spec), "--dry-run", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and re.search(message, err), err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("flag", "message"),
    [
        (["--workers", "-1"], "--workers must be an integer >= 1, or 0 (cores / threads), got -1"),
        (["--retries", "-1"], "--retries must be an integer >= 0, got -1"),
        (["--threads", "-2"], "--threads must be an integer >= 1, 0 (torch's default) or -1"),
        (["--gpus", "-1"], "--gpus must be >= 0, got -1.0"),
        (["--grace", "-1"], "--grace must be >= 0, got -1.0"),
    ],
)
def test_bad_sweep_flags_are_refused_before_any_run_even_in_a_dry_run(
    tmp_path: Path, capsys: pytest.CaptureFixture, flag: list[str], message: str
) -> None:
    spec = write_spec(tmp_path / "ok.json", SPEC)
    for dry in ([], ["--dry-run"]):
        assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), *flag, *dry]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "out").exists()
    assert main(["sweep", str(tmp_path), "--dry-run"]) == 2  # a folder where the spec should be
    assert "is a directory; expected a sweep spec file" in capsys.readouterr().err
    assert main(["sweep", str(spec), "--dry-run", "--engine", "ray", "--threads", "0"]) == 2  # whole CPUs
    assert "--threads must be an integer >= 1, got 0" in capsys.readouterr().err
    for bad in ({"workers": 0}, {"workers": -1}, {"workers": 1, "retries": -1}):
        with pytest.raises(ValueError, match="run_local needs workers >= 1 and retries >= 0"):
            run_local([], bad["workers"], 1, bad.get("retries", 0))


ONLINE_CPU = Path(__file__).resolve().parents[2] / "docs" / "results" / "online-cpu"


def test_a_committed_online_study_is_skipped_not_cleared_and_trained_again(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """The online-cpu study's committed runs (CSV and JSON, no checkpoint) placed where its spec puts
    them: the sweep skips the complete ones, and keeps, unstarted, one whose checkpoint is gone
    mid-run; before, both counted as new, and starting them cleared their logs."""
    runs = {r.run_dir.name: r for r in expand(load_spec(ONLINE_CPU / "spec.yaml"), tmp_path)}
    # the pilot's two runs of the study's tasks (radius 0, seed 1), among the study's committed runs
    committed = [
        run
        for task in ("dmc-walker-walk", "dmc-cheetah-run")
        for run in sorted((ONLINE_CPU / "runs" / "online-cpu" / task / "tdmpc2" / "_").glob("seed1-*"))
    ]
    assert len(committed) == 2
    for source in committed:
        shutil.copytree(source, runs[source.name].run_dir)
    done = [runs[s.name] for s in committed]

    def kept() -> list[dict[str, tuple[int, bytes]]]:  # the runs' files (the sweep writes its status.json beside them)
        return [snapshot(r.run_dir) for r in done]

    assert [examine(r.run_dir)[0] for r in done] == ["complete", "complete"]
    before = kept()
    outcomes = run_local(done, workers=1, threads_per_run=1)
    assert [o.status for o in outcomes] == ["skipped", "skipped"]
    assert kept() == before  # not a byte touched
    assert main(["sweep", str(ONLINE_CPU / "spec.yaml"), "--dry-run", "--out", str(tmp_path)]) == 0
    listed = capsys.readouterr().out
    assert all(f"{r.id}  complete" in listed for r in done) and listed.count(" new ") == 28

    # the same run cut to step 5,000 (past its checkpoints, every 1,000 steps), its checkpoint gone
    cut = done[0].run_dir / "train.csv"
    lines = cut.read_text().splitlines(keepends=True)
    cut.write_text("".join(line for line in lines if not line[0].isdigit() or int(line.split(",")[0]) <= 5000))
    state, why = examine(done[0].run_dir)
    assert state == "kept" and "reaches step 5000 of 10000" in why and "no checkpoint" in why
    before = kept()
    (outcome,) = run_local([done[0]], workers=1, threads_per_run=1)
    assert outcome.status == "attention" and "move it away" in outcome.error
    assert kept() == before
    for resume in (True, False):  # flatwm train on it refuses too, before touching anything
        cfg = done[0].config()
        cfg.resume = resume
        with pytest.raises(FileExistsError, match="no checkpoint to resume from"):
            plan_start(cfg, done[0].run_dir)
    assert kept() == before


def test_meta_json_says_whether_logs_without_a_checkpoint_are_a_whole_run(tmp_path: Path) -> None:
    """Runs since meta.json's ``complete``: it decides, where train.csv alone would misjudge (a last
    row short of the budget when ``steps`` ends mid-episode; a last row logged before a final save
    that never came); runs from before it are judged by train.csv."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps({"steps": 1250, "checkpoint_freq": 500}))
    (run_dir / "train.csv").write_text("step,episode_reward\n500,1.0\n1000,2.0\n")
    assert examine(run_dir)[0] == "kept"  # no meta.json's word: short of the budget, past a checkpoint
    (run_dir / "meta.json").write_text(json.dumps({"complete": True}))
    assert examine(run_dir)[0] == "complete"
    (run_dir / "train.csv").write_text("step,episode_reward\n500,1.0\n1000,2.0\n1250,3.0\n")
    (run_dir / "meta.json").write_text(json.dumps({"complete": False}))
    assert examine(run_dir)[0] == "kept"  # logged to the budget, but the run never finished
    (run_dir / "meta.json").write_text('{"compl')  # torn: train.csv decides
    assert examine(run_dir)[0] == "complete"
