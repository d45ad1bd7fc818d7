"""One bad run directory stops neither a report nor a diagnose; every error names its file."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest

from flatwm.cli import main
from flatwm.report.load import RunError, load_runs


def fake_run(root: Path, name: str, seed: int, rho: float) -> Path:
    run_dir = root / name
    run_dir.mkdir(parents=True)
    cfg = {"agent": "tdmpc2", "task": "dmc/dog-run", "seed": seed, "sam": {"rho": rho, "target": "dynamics"}}
    (run_dir / "config.json").write_text(json.dumps(cfg))
    (run_dir / "eval.csv").write_text(f"step,episode_reward\n0,1.0\n1000,{100 + seed + 1000 * rho}\n")
    return run_dir


def runs(root: Path) -> tuple[Path, Path]:
    for seed in (1, 2):
        fake_run(root, f"base{seed}", seed, 0.0)
        fake_run(root, f"sam{seed}", seed, 2.5e-5)
    torn = fake_run(root, "torn", 3, 0.0)
    (torn / "config.json").write_text('{"agent":\n')
    renamed = fake_run(root, "renamed", 3, 2.5e-5)
    (renamed / "eval.csv").write_text("step,reward\n0,1.0\n")
    return torn, renamed


def test_a_report_skips_bad_runs_naming_the_file(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    torn, renamed = runs(tmp_path / "runs")
    with pytest.raises(RunError, match=rf"^{torn / 'config.json'}: Expecting"):
        load_runs([torn])
    with pytest.raises(RunError, match=rf"^{renamed / 'eval.csv'}: no 'episode_reward' column"):
        load_runs([renamed])
    (tmp_path / "runs" / "sam1" / "diagnostics.json").write_text("{")
    out = tmp_path / "report"
    assert main(["report", str(tmp_path / "runs"), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"warning: skipped {torn}: {torn / 'config.json'}: Expecting value" in err
    assert f"warning: skipped {renamed}: {renamed / 'eval.csv'}: no 'episode_reward' column" in err
    text = (out / "report.md").read_text()
    assert "4 runs from" in text and "2 run directories could not be read" in text and str(torn) in text
    assert f"unreadable diagnostics.json and are left out:\n- {tmp_path / 'runs' / 'sam1' / 'diagnostics.json'}" in text
    assert "| dmc/dog-run | tdmpc2 | 1000 | 2 |" in text  # the good runs are all there

    assert main(["report", str(torn), "--out", str(tmp_path / "none")]) == 2
    assert f"{torn / 'config.json'}: Expecting value" in capsys.readouterr().err
    assert not (tmp_path / "none").exists()


def test_a_report_refuses_a_method_no_run_has_and_an_out_that_is_a_file(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    runs(tmp_path / "runs")
    out = tmp_path / "report"
    assert main(["report", str(tmp_path / "runs"), "--out", str(out), "--treated", "foo"]) == 2
    err = capsys.readouterr().err
    assert "--treated 'foo' matches no run; the runs' methods are ['tdmpc2', 'tdmpc2_sam']" in err
    assert main(["report", str(tmp_path / "runs"), "--out", str(out), "--control", "bar"]) == 2
    assert "--control 'bar' matches no run" in capsys.readouterr().err
    assert not out.exists()
    out.write_text("mine\n")
    assert main(["report", str(tmp_path / "runs"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--out {out} is a file" in err
    assert out.read_text() == "mine\n"


def test_a_sam_cost_below_one_is_refused_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    runs(tmp_path / "runs")
    out = tmp_path / "report"
    assert main(["report", str(tmp_path / "runs"), "--out", str(out), "--offline", "--sam-cost", "0.5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--sam-cost 0.5: expected a number >= 1" in err
    assert main(["report", str(tmp_path / "runs"), "--out", str(out), "--sam-cost", "0.9"]) == 2
    assert "--sam-cost 0.9: expected a number >= 1" in capsys.readouterr().err
    assert not out.exists()


def test_diagnose_goes_on_past_an_unreadable_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = []
    for name, content in (("a", b""), ("b", b"garbage")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "checkpoint.pt").write_bytes(content)
        bad.append(tmp_path / name / "checkpoint.pt")
    assert main(["diagnose", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    for path in bad:  # the first did not stop the second, and each warning names its file
        assert f"warning: skipped {path.parent}: unreadable checkpoint {path}: " in err
        assert path.exists()
    assert "none of the 2 runs could be diagnosed" in err and "Traceback" not in err
    # a bad radius is one line before any run is touched
    assert main(["diagnose", str(tmp_path), "--rho", "1e-2", "--rho", "-0.1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--rho -0.1: expected a finite radius >= 0" in err


def test_a_log_torn_by_a_kill_is_read_up_to_its_last_whole_row(tmp_path: Path) -> None:
    """A process killed while appending a row leaves its last line without a line end: the
    report reads every whole row, says which file it cut, and a resumed run's log does not glue
    its next row onto the torn one."""
    from flatwm.train.logging import CSVLog, read_rows

    run = fake_run(tmp_path, "cut", 1, 0.0)
    (run / "eval.csv").write_text("step,episode_reward\n0,1.0\n1000,101.0\n2000,15")  # the kill, mid-row
    with pytest.warns(UserWarning, match=rf"{run / 'eval.csv'}: its last line is incomplete"):
        assert [r["step"] for r in read_rows(run / "eval.csv")] == ["0", "1000"]
    with pytest.warns(UserWarning, match="incomplete"):
        (record,) = load_runs([run])
    assert record.evals == {0: 1.0, 1000: 101.0}
    with pytest.warns(UserWarning, match="incomplete"):
        log = CSVLog(run / "eval.csv")  # a resume opens the log: the torn line goes
    log.write({"step": 2000, "episode_reward": 150.0})
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # whole again: no warning
        assert [r["episode_reward"] for r in read_rows(run / "eval.csv")] == ["1.0", "101.0", "150.0"]
    assert read_rows(tmp_path / "missing.csv") == []


def test_a_run_resumed_across_a_new_log_column_is_read_with_the_cells_it_has(tmp_path: Path) -> None:
    run = fake_run(tmp_path, "resumed", 1, 0.0)
    # rows logged before the column came in are empty there (CSVLog rewrites the header, not the past)
    (run / "value_error.csv").write_text(
        "step,episode,v_hat,v_mc,abs_error,centred_mae_states\n0,0,1,2,1,\n5,0,1,3,2,0.5\n"
    )
    (record,) = load_runs([run])
    assert record.value_errors == [
        {"step": 0.0, "episode": 0.0, "v_hat": 1.0, "v_mc": 2.0, "abs_error": 1.0},
        {"step": 5.0, "episode": 0.0, "v_hat": 1.0, "v_mc": 3.0, "abs_error": 2.0, "centred_mae_states": 0.5},
    ]
