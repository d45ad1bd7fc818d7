"""What a single run guarantees without training: its lock, refused values, readable errors."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from flatwm import cli
from flatwm.agents.tdmpc2 import TDMPC2Config
from flatwm.agents.twister import TwisterConfig
from flatwm.config import ConfigError, build, help_lines, to_dict
from flatwm.train import checkpoint
from flatwm.train.lock import RunLockedError, hold_run_lock, run_lock_held
from flatwm.train.logging import CSVLog

SRC = str(Path(__file__).resolve().parents[2] / "src")


def test_one_holder_per_run_dir_and_the_lock_goes_with_the_holder(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    assert not run_lock_held(run_dir) and not run_dir.exists()  # asking creates nothing
    with hold_run_lock(run_dir):
        assert run_lock_held(run_dir)
        with pytest.raises(
            RunLockedError, match=rf"{run_dir} is in use by another flatwm process \(pid {os.getpid()}\)"
        ):
            with hold_run_lock(run_dir):
                pass
    assert not run_lock_held(run_dir)


def test_kill_9_never_leaves_a_run_locked(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            f"from pathlib import Path\nfrom flatwm.train.lock import hold_run_lock\n"
            f"with hold_run_lock(Path({str(run_dir)!r})):\n    input()",
        ],
        env={**os.environ, "PYTHONPATH": SRC},
        stdin=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60
        while not run_lock_held(run_dir):
            assert holder.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert not run_lock_held(run_dir)
    with hold_run_lock(run_dir):
        pass


BAD_VALUES = [
    (TDMPC2Config, {"steps": -5}, "steps must be >= 1"),
    (TDMPC2Config, {"eval_freq": 0}, "eval_freq must be >= 1"),
    (TDMPC2Config, {"eval_freq": -1}, "eval_freq must be >= 1"),
    (TDMPC2Config, {"batch_size": 0}, "batch_size must be >= 1"),
    (TDMPC2Config, {"horizon": 0}, "horizon must be >= 1"),
    (TDMPC2Config, {"eval_episodes": 0}, "eval_episodes must be >= 1"),
    (TDMPC2Config, {"checkpoint_freq": -5}, "checkpoint_freq must be >= 0"),
    (TDMPC2Config, {"seed_steps": -7}, "seed_steps must be >= 1, or -1"),
    (
        TDMPC2Config,
        {"threads": -2},
        r"threads must be >= 1, 0 \(torch.s default\) or -1 \(follow the free cores\), got -2",
    ),
    (TDMPC2Config, {"discount_min": 2}, r"discount_min must be in \[0, 1\]"),
    (TDMPC2Config, {"discount_min": 0.99, "discount_max": 0.9}, r"discount_max must be in \[0.99, 1\]"),
    (TDMPC2Config, {"lr": float("nan")}, "lr must be > 0, got nan"),
    (TDMPC2Config, {"seed": -1}, "seed must be in"),
    (TDMPC2Config, {"simnorm_dim": 0}, "simnorm_dim must be >= 1"),
    (TDMPC2Config, {"divergence_guard": -1}, "divergence_guard must be >= 0"),
    (TDMPC2Config, {"keep_checkpoints": [5000, 0]}, r"keep_checkpoints must be steps >= 1 \(integers\), got \[0\]"),
    (TDMPC2Config, {"final_eval_episodes": -1}, "final_eval_episodes must be >= 0"),
    (
        TDMPC2Config,
        {"task": "atari/Pong"},
        "agent=tdmpc2 trains on dmc/, gym/, humanoidbench/ tasks .*, got task=atari/Pong",
    ),
    (TwisterConfig, {"task": "dmc/walker-walk"}, "agent=twister trains on atari/ tasks"),
    (TwisterConfig, {"task": "gym/Pendulum-v1"}, "agent=twister trains on atari/ tasks"),
    (TwisterConfig, {"gamma": 1.5}, r"gamma must be in \[0, 1\]"),
    (TwisterConfig, {"steps": 0}, "steps must be >= 1"),
    (TwisterConfig, {"model_lr": 0}, "model_lr must be > 0"),
    (TwisterConfig, {"dropout": 1.0}, r"dropout must be in \[0, 1\)"),
]


@pytest.mark.parametrize(
    ("cls", "values", "message"),
    BAD_VALUES,
    ids=[f"{c.__name__}-" + ",".join(f"{k}={v}" for k, v in values.items()) for c, values, _ in BAD_VALUES],
)
def test_bad_values_are_refused_at_parse_time(cls: type, values: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        build(cls, values)


def test_train_refuses_a_bad_value_before_making_the_run_dir(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run_dir = tmp_path / "run"
    assert cli.main(["train", "agent=tdmpc2", "task=atari/Pong", f"run_dir={run_dir}"]) == 2
    assert "agent=tdmpc2 trains on" in capsys.readouterr().err
    assert not run_dir.exists()


def test_help_shows_the_declared_defaults() -> None:
    lines = help_lines(TDMPC2Config)
    assert any(line.startswith("  sam.rho (float, default -1.0): ") for line in lines)  # not SAMConfig's 0.0
    assert any(line.startswith("  enc_dim (int, default -1): ") for line in lines)
    assert any(line.startswith("  sam.target (str, default 'dynamics')") for line in help_lines(TwisterConfig))


def test_every_run_command_s_help_lists_the_keys_it_takes(capsys: pytest.CaptureFixture) -> None:
    from flatwm.cli.runs import BENCH_KEYS, COMMANDS, EVAL_KEYS, RENDER_KEYS
    from flatwm.train.offline import ONLINE_ONLY

    listed = {}
    for command in COMMANDS:
        assert cli.main([command, "--help"]) == 0
        out = capsys.readouterr().out
        listed[command] = {line.split()[0].rstrip(",") for line in out.splitlines() if line.startswith("  ")}
    assert {"agent", "task", "sam.rho", "steps"} <= listed["train"]
    assert {"updates", "data_dir", "sam.rho"} <= listed["offline"]
    assert not listed["offline"] & set(ONLINE_ONLY)  # keys an offline run refuses are not offered
    assert {"checkpoint", "video", *EVAL_KEYS} <= listed["eval"]
    assert listed["render"] == set(RENDER_KEYS)
    assert listed["bench"] == set().union(*BENCH_KEYS.values())


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage", "not_a_checkpoint"])
def test_an_unreadable_checkpoint_is_one_error_naming_the_file(tmp_path: Path, damage: str) -> None:
    path = tmp_path / "checkpoint.pt"
    checkpoint.save(path, {"config": {}, "agent": {"w": torch.zeros(256)}, "loop": {}})
    data = path.read_bytes()
    content = {"empty": b"", "truncated": data[: len(data) // 2], "garbage": b"not a checkpoint\n" * 8}
    if damage == "not_a_checkpoint":
        torch.save(torch.zeros(3), path)
    else:
        path.write_bytes(content[damage])
    for mmap in (False, True):
        with pytest.raises(checkpoint.CheckpointError, match=str(path)) as err:
            checkpoint.load(path, mmap=mmap)
        assert "\n" not in str(err.value)
    assert path.exists()  # reported, never deleted


def test_eval_of_an_empty_checkpoint_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    assert cli.main(["eval", f"checkpoint={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"cannot read checkpoint {tmp_path / 'checkpoint.pt'}" in err


def test_a_failed_checkpoint_rename_keeps_the_previous_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "checkpoint.pt"
    checkpoint.save(path, {"config": {}, "agent": {}, "loop": {"step": 1}})

    def refused(src: object, dst: object) -> None:
        raise PermissionError(13, "Permission denied", str(dst))

    monkeypatch.setattr(checkpoint.os, "replace", refused)
    with pytest.raises(PermissionError):
        checkpoint.save(path, {"config": {}, "agent": {}, "loop": {"step": 2}})
    monkeypatch.undo()
    assert checkpoint.load(path)["loop"]["step"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]  # no torn .tmp beside it


def test_an_interrupted_csv_header_rewrite_loses_no_row(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    log = CSVLog(tmp_path / "train.csv")
    log.write({"step": 1, "a": 1.0})

    def interrupted(self: csv.DictWriter, rows: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(csv.DictWriter, "writerows", interrupted)
    with pytest.raises(KeyboardInterrupt):
        log.write({"step": 2, "a": 2.0, "b": 3.0})  # a new column: the header is rewritten
    monkeypatch.undo()
    assert CSVLog(tmp_path / "train.csv").rows() == [{"step": "1", "a": "1.0"}]


def test_resume_ignores_how_run_dir_is_spelled_but_not_real_changes() -> None:
    defaults = to_dict(TDMPC2Config())
    saved = to_dict(TDMPC2Config(run_dir="/abs/path/base1"))
    checkpoint.refuse_changed_config(saved, {**saved, "run_dir": "base1"}, defaults)
    checkpoint.refuse_changed_config(saved, {**saved, "divergence_guard": 1e6}, defaults)
    with pytest.raises(ValueError, match=r"'lr': \(0.0003, 0.001\)"):
        checkpoint.refuse_changed_config(saved, {**saved, "run_dir": "elsewhere", "lr": 1e-3}, defaults)


@pytest.mark.parametrize(
    ("arg", "message"),
    [
        ("repeats=abc", "repeats must be of type int, got 'abc'"),
        ("repeats=0", "repeats must be >= 1"),
        ("compile=1", "compile must be of type bool"),
    ],
)
def test_bench_refuses_ill_typed_values(arg: str, message: str, capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["bench", "tdmpc2", arg]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["describe", "steps=abc"], "bad value for 'steps': 'abc' is not an int"),
        (["describe", "seed=1.5"], "bad value for 'seed': 1.5 is not an int"),
        (["describe", "save_buffer=maybe"], "bad value for 'save_buffer': 'maybe' is not true or false"),
        (["describe", "keep_checkpoints=abc"], "'keep_checkpoints': 'abc' is not a list of int"),
        (["describe", "exp_name=${nope}"], "cannot read 'exp_name=${nope}': Interpolation key 'nope' not found"),
        (["bench", "tdmpc2", "device=gpu"], "device must be auto, cpu, cuda or cuda:N, got 'gpu'"),
        (["bench", "tdmpc2", "rho=-1"], "rho must be >= 0, got -1"),
        (["render", "task=dmc/cartpole-swingup", "width=abc"], "width must be an integer >= 1, got 'abc'"),
        (["render", "task=dmc/cartpole-swingup", "steps=-1"], "steps must be an integer >= 0, got -1"),
        (["render", "task=dmc/cartpole-swingup", "bogus=1"], "got ['bogus']"),
        (
            ["diagnose", "/nonexistent", "--splits", "bogus"],
            "--splits must be some of ['train', 'common'], got ['bogus']",
        ),
        (["diagnose", "/nonexistent", "--k", "0"], "--k must be an integer >= 1, got 0"),
        (["diagnose", "/nonexistent", "--max-iter", "2"], "--max-iter must be an integer >= 3, got 2"),
        (["diagnose", "/nonexistent", "--spread-batches", "0"], "--spread-batches must be an integer >= 1, got 0"),
        (["diagnose", "/nonexistent", "--open-loop", "-1"], "--open-loop must be an integer >= 0 (0: none), got -1"),
        (["describe", "keep_checkpoints=[5000,abc]"], "'keep_checkpoints': [5000, 'abc'] is not a list of int"),
    ],
)
def test_bad_values_are_one_line_naming_the_value_and_what_is_accepted(
    argv: list[str], message: str, capsys: pytest.CaptureFixture
) -> None:
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and message in captured.err, captured.err
    assert not captured.out  # diagnose: refused before its table's header


def test_an_unreadable_init_file_or_a_file_as_run_dir_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    (tmp_path / "empty.pt").write_bytes(b"")
    assert cli.main(["describe", "task=dmc/cartpole-swingup", f"init={tmp_path / 'empty.pt'}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"cannot read checkpoint {tmp_path / 'empty.pt'}" in err
    assert cli.main(["train", "task=dmc/cartpole-swingup", f"run_dir={tmp_path / 'empty.pt'}"]) == 2
    assert "is a file; expected a directory" in capsys.readouterr().err
    assert (tmp_path / "empty.pt").read_bytes() == b""  # kept as it was


# an I/O error (EIO) cannot be made on this machine's disks, so it is injected where the bytes go
def test_an_io_error_in_a_checkpoint_write_is_one_line_and_keeps_the_previous_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno

    path = tmp_path / "checkpoint.pt"
    checkpoint.save(path, {"config": {}, "agent": {}, "loop": {"step": 1}})

    def fails_midway(obj: object, f: object) -> None:
        f.write(b"PK\x03\x04 half a checkpoint")  # type: ignore[attr-defined]
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(checkpoint.torch, "save", fails_midway)
    with pytest.raises(OSError) as err:
        checkpoint.save(path, {"config": {}, "agent": {}, "loop": {"step": 2}})
    assert err.value.errno == errno.EIO
    assert str(err.value) == (
        f"[Errno 5] cannot write checkpoint {path}: Input/output error; the previous checkpoint is kept"
    )
    monkeypatch.undo()
    assert checkpoint.load(path)["loop"]["step"] == 1 and sorted(p.name for p in tmp_path.iterdir()) == [path.name]

    monkeypatch.setattr(checkpoint.shutil, "copyfileobj", lambda source, f: fails_midway(None, f))
    with pytest.raises(OSError, match=rf"cannot write checkpoint copy {tmp_path / 'checkpoint_9.pt'}: Input/output"):
        checkpoint.copy(path, tmp_path / "checkpoint_9.pt")
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_an_io_error_in_a_log_append_is_one_line_and_keeps_every_complete_row(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno

    log = CSVLog(tmp_path / "train.csv")
    log.write({"step": 1, "a": 1.0})
    real_open = Path.open

    def eio_on_append(self: Path, mode: str = "r", *args: object, **kwargs: object):  # noqa: ANN202
        if mode == "a":
            raise OSError(errno.EIO, "Input/output error")
        return real_open(self, mode, *args, **kwargs)

    monkeypatch.setattr(Path, "open", eio_on_append)
    with pytest.raises(OSError, match=r"cannot write .*train.csv: Input/output error; its complete rows are kept"):
        log.write({"step": 2, "a": 2.0})
    monkeypatch.undo()
    assert CSVLog(tmp_path / "train.csv").rows() == [{"step": "1", "a": "1.0"}]


@pytest.mark.parametrize(
    ("steps", "eval_freq", "episode", "falls"),
    [
        (10000, 2000, 500, True),  # the pilot's design
        (500, 300, 500, True),  # the evaluation due at 300 waits for the boundary at 500, the last step
        (1000, 400, 500, True),  # the one due at 800 waits for 1000
        (10250, 2000, 500, False),  # the last step ends no episode
        (600, 300, 500, False),  # the evaluation due at 600 would wait for 1000, past the end
        (1000, 700, 250, False),  # the last one due (700) runs at 750, an episode before the end
    ],
)
def test_final_eval_episodes_is_refused_where_no_evaluation_falls_on_the_last_step(
    steps: int, eval_freq: int, episode: int, falls: bool
) -> None:
    from flatwm.train.loop import check_final_evaluation

    cfg = build(TDMPC2Config, {"steps": steps, "eval_freq": eval_freq, "final_eval_episodes": 5})
    if falls:
        check_final_evaluation(cfg, episode, episodic=False)
    else:
        with pytest.raises(
            ValueError, match=f"final_eval_episodes=5: no evaluation falls on the last step \\(steps={steps}"
        ):
            check_final_evaluation(cfg, episode, episodic=False)
    check_final_evaluation(build(TDMPC2Config, {"steps": steps, "eval_freq": eval_freq}), episode, episodic=False)
