"""The front page and the docs: every relative link resolves, the docs index links every page,
the README stays a front page, every `flatwm` command the README shows parses, and the offline
study's write-up says what its raw runs give."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page: Path) -> None:
    broken = []
    for target in LINK.findall(page.read_text()):
        if target.startswith(("http://", "https://", "mailto:", "#")):
            continue
        path = target.split("#", 1)[0]
        if path and not (page.parent / path).exists():
            broken.append(target)
    assert not broken, f"{page.relative_to(ROOT)}: {broken}"


def test_the_docs_index_links_every_page() -> None:
    index = (ROOT / "docs" / "index.md").read_text()
    linked = {(ROOT / "docs" / t.split("#")[0]).resolve() for t in LINK.findall(index)}
    pages = {p.resolve() for p in (ROOT / "docs").glob("*.md") if p.name != "index.md"}
    assert pages <= linked, sorted(str(p.relative_to(ROOT)) for p in pages - linked)


def test_the_readme_is_a_front_page() -> None:
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 200
    first = "\n".join(lines[:80])
    for must in ("## Install", "## Two commands", "make demo", "make test", "sam_backward"):
        assert must in first, must


def _readme_commands() -> list[list[str]]:
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", text, re.S)
    commands = []
    for block in blocks:
        for line in block.splitlines():
            line = line.split("#", 1)[0].strip()
            if line.startswith("flatwm ") and "..." not in line:
                commands.append(shlex.split(line)[1:])
    return commands


def test_every_readme_command_parses() -> None:
    """Each command's arguments parse, and a `flatwm train` command's keys build its config
    (an unknown key or a bad value would be refused there)."""
    from flatwm.cli import _config, build_parser

    commands = _readme_commands()
    assert len(commands) >= 8
    parser = build_parser()
    for argv in commands:
        args = parser.parse_args(argv)  # argparse exits (SystemExit) on a command it cannot parse
        if argv[0] == "train" and "--help" not in argv:
            _config(args.overrides)


RESULTS = ROOT / "docs" / "results"


def _run_script(*command: str | Path) -> subprocess.CompletedProcess[str]:
    """A study's script run by this interpreter, its output captured."""
    return subprocess.run([sys.executable, *map(str, command)], capture_output=True, text=True, timeout=120)


def _output(*command: str | Path) -> str:
    """What a study's script prints, having exited 0."""
    done = _run_script(*command)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_the_offline_studys_tables_and_quoted_figures_are_what_its_raw_runs_give() -> None:
    pytest.importorskip("scipy.stats")
    assert "0 mismatches" in _output(RESULTS / "offline-mechanism" / "check_numbers.py")


def test_the_rho_zero_studys_summary_is_what_its_raw_runs_give() -> None:
    pytest.importorskip("scipy.stats")
    study = RESULTS / "rho-zero"
    baselines = RESULTS / "offline-mechanism" / "runs" / "offline-tiny-radii"
    out = _output(study / "variants.py", "summary", "--out", study / "runs", "--baselines", baselines)
    assert out == (study / "summary.md").read_text()


def test_the_online_reports_paired_tests_are_what_an_independent_recomputation_gives(tmp_path: Path) -> None:
    """flatwm report's "Each SAM arm against radius 0" on the re-trained cpu-mini runs against
    docs/results/online-cpu/check_returns.py (stdlib + scipy), and a changed figure is caught."""
    pytest.importorskip("scipy.stats")
    pytest.importorskip("matplotlib")
    from flatwm.cli import main

    runs = RESULTS / "kernel-fix" / "cpu-mini-retrained"
    assert main(["report", str(runs), "--out", str(tmp_path), "--sam-cost", "1.3"]) == 0
    check = (RESULTS / "online-cpu" / "check_returns.py", runs, "--sam-cost", "1.3")
    out = _output(*check, "--report", tmp_path / "report.md")
    assert "\n16 tests and 4 Fisher combinations checked" in out and "0 mismatches" in out
    report = tmp_path / "report.md"
    text = report.read_text()
    report.write_text(
        text.replace("| 165.7 | 176.1 |", "| 165.7 | 186.1 |", 1).replace(
            "| 0.9547 | 0.9709 |", "| 0.9547 | 0.9809 |", 1
        )
    )
    done = _run_script(*check, "--report", report)
    assert done.returncode == 1 and "radius 0: report 186.1, recomputed 176.1" in done.stderr
    assert "'common lambda_max @end') radius 0: report 0.9809, recomputed 0.9709" in done.stderr  # the mechanism's
    # seed 1 left out: the report given only seeds 2 and 3's runs, the check told the same
    without = tmp_path / "without-seed-1"
    assert (
        main(["report", *map(str, sorted(runs.glob("*/*/*/seed[23]-*"))), "--out", str(without), "--sam-cost", "1.3"])
        == 0
    )
    out = _output(*check, "--seeds", "2,3", "--report", without / "report.md")
    assert "\n16 tests and 4 Fisher combinations checked" in out and "0 mismatches" in out


def test_the_walker_run_re_measurement_tables_are_what_the_committed_runs_give() -> None:
    pytest.importorskip("scipy.stats")
    runs = RESULTS / "offline-mechanism" / "runs"
    out = _output(
        RESULTS / "kernel-fix" / "walker3000_tables.py",
        runs / "offline-walker-3000",
        runs / "offline-walker-3000-7fdc9c1",
    )
    assert out == (RESULTS / "kernel-fix" / "walker-3000-tables.md").read_text()


def test_the_batch_size_tables_are_what_the_committed_runs_give() -> None:
    pytest.importorskip("scipy.stats")
    study = RESULTS / "offline-mechanism"
    out = _output(study / "batch_size.py", study / "runs" / "offline-walker-3000", study / "runs" / "offline-batch-256")
    assert out == (study / "batch-size.md").read_text()


def test_the_online_pilots_table_is_what_its_committed_runs_give() -> None:
    pytest.importorskip("torch")
    study = RESULTS / "online-cpu"
    out = _output(study / "pilot.py", study / "runs" / "online-cpu", "--random", study / "random-policy.csv")
    assert out == (study / "pilot.md").read_text()


def test_the_online_studys_cost_table_sums_the_runs_own_wall_times(tmp_path: Path) -> None:
    """cost.py on the committed pilot runs (85 and 86 minutes, from pilot.md), and an unfinished run
    counted apart, not as finished."""
    pytest.importorskip("torch")
    study = RESULTS / "online-cpu"
    # the pilot's three runs (radius 0, seed 1), apart from the study's runs committed beside them
    for run in sorted((study / "runs" / "online-cpu").glob("*/tdmpc2/_/seed1-*")):
        shutil.copytree(run, tmp_path / "runs" / run.relative_to(study / "runs" / "online-cpu"))
    out = _output(study / "cost.py", tmp_path / "runs")
    assert "| dmc/walker-walk | radius 0 | 1 | 85 min (85-85) | 0.39 s | 104 s | 1.4 |" in out
    assert "| dmc/finger-spin | radius 0 | 1 | 125 min (125-125) | 0.55 s | 148 s | 2.1 |" in out
    assert "Finished runs: 3, 4.9 core-hours; unfinished: 0" in out
    train = next((tmp_path / "runs").rglob("dmc-walker-walk/*/*/*/train.csv"))
    rows = train.read_text().splitlines()
    train.write_text("\n".join(rows[:-4]) + "\n")  # its last four episodes not yet run
    out = _output(study / "cost.py", tmp_path / "runs")
    assert "| dmc/walker-walk | radius 0 | 0 | - | - | - | 0.0 |" in out
    assert "Finished runs: 2, 3.5 core-hours; unfinished: 1, " in out


def test_the_humanoidbench_rollout_table_quotes_the_official_golden_values() -> None:
    """Each row's official side is the committed golden rollout's, and flatwm's side is within the
    golden test's tolerance of it: a row overwritten by another table, or left stale by a
    re-measurement, fails here."""
    import json

    sys.path.insert(0, str(ROOT / "tests" / "integration"))
    try:
        from humanoidbench_tolerances import CONTACT_DISCOUNTED, RETURN_TOL, STEP_TOL
    finally:
        sys.path.pop(0)
    golden = {
        r: json.loads((ROOT / f"tests/data/humanoidbench/golden_{r}.json").read_text())["tasks"]
        for r in ("h1", "h1hand")
    }
    text = (ROOT / "docs" / "humanoidbench.md").read_text()
    table = text.split("| task | h1 held | h1 fixed | h1hand held | h1hand fixed |", 1)[1].split("\n\n", 1)[0]
    cell = re.compile(r"([\d.]+) / ([\d.]+), (\d+|-) / (\d+|-)")
    rows = {}
    for line in table.strip().splitlines()[1:]:
        name, *cells = [c.strip() for c in line.strip("|").split("|")]
        rows[name] = cells
    assert set(rows) == set(golden["h1"]), sorted(set(rows) ^ set(golden["h1"]))
    for name, cells in rows.items():
        assert len(cells) == 4, (name, cells)
        for (robot, kind), c in zip([(r, k) for r in ("h1", "h1hand") for k in ("held", "fixed")], cells):
            m = cell.fullmatch(c)
            assert m, (name, robot, kind, c)
            ours, official, our_end, official_end = m.groups()
            want = golden[robot][name][kind]
            assert float(official) == round(want["return"], 2), (name, robot, kind, c, want)
            assert official_end == ("-" if want["terminated_at"] is None else str(want["terminated_at"])), (name, c)
            assert abs(float(ours) - float(official)) <= CONTACT_DISCOUNTED.get(name, RETURN_TOL) * float(official)
            assert (our_end == "-") == (official_end == "-"), (name, robot, kind, c)
            if our_end != "-":
                assert abs(int(our_end) - int(official_end)) <= STEP_TOL, (name, robot, kind, c)
