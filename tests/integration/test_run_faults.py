"""A single run under faults: a second writer, moved directories, early deaths, Ctrl-C, divergence.

Runs are TD-MPC2 on gym/Pendulum-v1 (200-step episodes) at the tiny size, most of them shorter
than their seeding so that they never update: seconds each.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

pytest.importorskip("gymnasium")

from tiny import TINY_TDMPC2, run_config  # noqa: E402

from flatwm import cli  # noqa: E402
from flatwm.agents.tdmpc2 import TDMPC2Config  # noqa: E402
from flatwm.train import checkpoint  # noqa: E402
from flatwm.train.lock import hold_run_lock, run_lock_held  # noqa: E402
from flatwm.train.loop import DivergedError, Trainer  # noqa: E402
from flatwm.train.run import train  # noqa: E402

# 250 random steps, a checkpoint at the episode boundary of step 200, one evaluation at step 0
QUICK = {
    **TINY_TDMPC2,
    "task": "gym/Pendulum-v1",
    "seed_steps": 300,
    "steps": 250,
    "eval_freq": 1000,
    "eval_episodes": 1,
    "checkpoint_freq": 200,
    "threads": 1,
    "mpc": False,  # evaluate with the policy prior: no planning
}


def config(run_dir: Path | str, **overrides: object) -> TDMPC2Config:
    return run_config(TDMPC2Config, QUICK, run_dir, **overrides)


def args(run_dir: Path, **overrides: object) -> list[str]:
    return [f"{k}={v}" for k, v in {**QUICK, "run_dir": run_dir, **overrides}.items()]


def interrupt_at(monkeypatch: pytest.MonkeyPatch, call: int) -> None:
    """Ctrl-C on the ``call``-th random action (at step ``call - 1``)."""
    calls = {"n": 0}
    original = Trainer._random_action

    def action(self: Trainer):  # noqa: ANN202
        calls["n"] += 1
        if calls["n"] == call:
            raise KeyboardInterrupt
        return original(self)

    monkeypatch.setattr(Trainer, "_random_action", action)


def test_a_second_writer_is_refused_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run_dir = tmp_path / "run"
    with hold_run_lock(run_dir):  # as a first `flatwm train` holds it
        before = sorted(p.name for p in run_dir.iterdir())
        assert cli.main(["train", *args(run_dir)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{run_dir} is in use by another flatwm process" in err
        assert sorted(p.name for p in run_dir.iterdir()) == before
    train(config(run_dir))
    assert not run_lock_held(run_dir)  # released when the run ends


def test_a_moved_run_resumes_from_a_relative_or_new_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    interrupt_at(monkeypatch, 231)
    with pytest.raises(KeyboardInterrupt):
        train(config("base1"))  # relative
    monkeypatch.undo()
    moved = tmp_path / "elsewhere" / "base1"
    shutil.move(tmp_path / "base1", moved)
    train(config(moved, resume=True))  # absolute, elsewhere
    state = checkpoint.load(moved / checkpoint.CHECKPOINT)
    assert state["loop"]["complete"] and state["loop"]["step"] == 251
    with pytest.raises(ValueError, match=r"differs from the checkpoint's: \{'seed'"):
        train(config(moved, resume=True, seed=2))


def test_a_run_killed_before_its_first_checkpoint_restarts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "notes.txt").write_text("mine\n")
    interrupt_at(monkeypatch, 100)
    with pytest.raises(KeyboardInterrupt):
        train(config(run_dir))
    monkeypatch.undo()
    assert (run_dir / "eval.csv").exists() and not (run_dir / checkpoint.CHECKPOINT).exists()
    with pytest.raises(FileExistsError, match="stopped before its first checkpoint; pass resume=true"):
        train(config(run_dir))
    with pytest.raises(ValueError, match="differs"):
        train(config(run_dir, resume=True, lr=1e-3))  # a restart is still the same run
    train(config(run_dir, resume=True))
    assert [line.split(",")[0] for line in (run_dir / "eval.csv").read_text().splitlines()] == ["step", "0"]
    assert (run_dir / "notes.txt").read_text() == "mine\n"  # the user's file stays
    assert checkpoint.load(run_dir / checkpoint.CHECKPOINT)["loop"]["complete"]


def test_seed_steps_shorter_than_an_episode_is_refused_before_any_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="seed_steps=100 is shorter than one episode"):
        train(config(tmp_path / "run", seed_steps=100))
    assert not (tmp_path / "run").exists()


def test_a_final_evaluation_that_cannot_fall_on_the_last_step_is_refused_before_any_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="final_eval_episodes=2: no evaluation falls on the last step"):
        train(config(tmp_path / "run", final_eval_episodes=2, steps=130))
    assert not (tmp_path / "run").exists()


def test_ctrl_c_exits_130_and_keeps_the_last_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    run_dir = tmp_path / "run"
    interrupt_at(monkeypatch, 231)
    assert cli.main(["train", *args(run_dir)]) == 130
    err = capsys.readouterr().err
    assert (
        err
        == f"flatwm train: interrupted; its last checkpoint, {run_dir / 'checkpoint.pt'}, is kept: continue it with resume=true\n"
    )
    assert checkpoint.load(run_dir / checkpoint.CHECKPOINT)["loop"]["step"] == 200
    assert not list(run_dir.glob("*.tmp")) and not run_lock_held(run_dir)


def test_a_failed_checkpoint_rename_is_a_one_line_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    original = checkpoint.os.replace

    def replace(src: str, dst: str) -> None:
        if Path(dst).name == checkpoint.CHECKPOINT:
            raise PermissionError(13, "Permission denied", str(dst))
        original(src, dst)

    monkeypatch.setattr(checkpoint.os, "replace", replace)
    run_dir = tmp_path / "run"
    assert cli.main(["train", *args(run_dir)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Permission denied" in err and str(run_dir / "checkpoint.pt") in err
    assert not list(run_dir.glob("*.tmp"))


def test_an_unusable_run_dir_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "file").write_text("")
    assert cli.main(["train", *args(tmp_path / "file" / "run")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(tmp_path / "file") in err


def test_resume_of_a_corrupt_checkpoint_names_it_and_keeps_it(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    train(config(run_dir))
    path = run_dir / checkpoint.CHECKPOINT
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(checkpoint.CheckpointError, match=f"cannot read checkpoint {path}"):
        train(config(run_dir, resume=True))
    assert path.stat().st_size == 1000


def test_a_diverging_run_stops_naming_step_and_loss(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    with pytest.raises(
        DivergedError, match=r"training diverged at step 200: \w+_loss=\S+ \(beyond divergence_guard=1000\)"
    ):
        train(config(run_dir, lr=1e4, seed_steps=200, steps=201))
    assert checkpoint.load(run_dir / checkpoint.CHECKPOINT)["loop"]["step"] == 200  # the last good one


def test_sigterm_to_a_real_training_process_checkpoints_and_exits_75(tmp_path: Path) -> None:
    """What a scheduler does: SIGTERM to the process, mid-run. It writes a checkpoint where it
    stands, records preempted.json, and exits 75 saying how to continue."""
    import json
    import signal
    import subprocess
    import sys
    import time

    from flatwm.train.preempt import PREEMPTED_EXIT

    run_dir = tmp_path / "run"
    keys = {**TINY_TDMPC2, "task": "dmc/cartpole-swingup", "seed_steps": 500, "steps": 20_000, "eval_freq": 100_000}
    keys.update(eval_first=False, checkpoint_freq=0, threads=1, run_dir=run_dir)
    proc = subprocess.Popen(
        [sys.executable, "-m", "flatwm", "train", *(f"{k}={v}" for k, v in keys.items())],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "train.csv").exists():  # the first episode (500 random steps) is logged
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.2)
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == PREEMPTED_EXIT, err
    assert "preempted by SIGTERM at step" in err and "resume=true" in err
    record = json.loads((run_dir / "preempted.json").read_text())
    saved = checkpoint.load(run_dir / checkpoint.CHECKPOINT)
    assert record["step"] == saved["loop"]["step"] >= 500 and not saved["loop"]["complete"]


@contextlib.contextmanager
def small_disk(path: Path, size: str) -> Iterator[Path]:
    """A real tmpfs of ``size`` mounted at ``path`` (root only; the test is skipped elsewhere)."""
    path.mkdir()
    if (
        os.geteuid() != 0
        or subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)]).returncode
    ):
        pytest.skip("needs root and mount -t tmpfs to make a full disk")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_a_full_disk_is_one_line_naming_the_checkpoint_and_leaves_no_partial_file(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    with small_disk(tmp_path / "disk", "256k") as disk:
        run_dir = disk / "run"
        assert cli.main(["train", *args(run_dir)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("flatwm train: error: [Errno 28] cannot write checkpoint ")
        assert f"{run_dir / 'checkpoint.pt'}: No space left on device" in err[-1]
        assert not list(run_dir.glob("*.tmp"))
        assert (run_dir / "config.json").exists()  # what was written before is still there


def test_a_full_disk_during_a_collection_names_the_dataset(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    with small_disk(tmp_path / "disk", "8k") as disk:
        args = ["collect", "task=dmc/cartpole-swingup", "episodes=1", f"data_dir={disk}", "progress=false"]
        assert cli.main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert "[Errno 28] cannot write " in err and "No space left on device" in err, err
        assert "cartpole-swingup" in err and not list(disk.rglob("*.tmp"))


def test_a_full_disk_under_a_report_or_a_video_is_one_line_and_leaves_no_partial_file(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    import errno

    import numpy as np

    runs = Path(__file__).parents[2] / "docs" / "results" / "offline-mechanism" / "runs" / "offline-walker-3000"
    with small_disk(tmp_path / "disk", "16k") as disk:
        assert cli.main(["report", "--offline", str(runs), "--out", str(disk / "report")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("flatwm report: error: [Errno 28] cannot write "), err
        assert "No space left on device; the files written before it are kept" in err[0]
        assert not list(disk.rglob("*.tmp"))

        pytest.importorskip("cv2")
        from flatwm.train.video import write_mp4

        frames = [np.random.default_rng(i).integers(0, 255, (120, 160, 3), dtype=np.uint8) for i in range(30)]
        with pytest.raises(OSError) as caught:
            write_mp4(frames, disk / "videos" / "step_0.mp4", 30.0)
        assert caught.value.errno == errno.ENOSPC
        assert f"cannot write video {disk / 'videos' / 'step_0.mp4'}: No space left on device" in str(caught.value)
        assert not list((disk / "videos").iterdir())
