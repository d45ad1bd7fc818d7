"""Sweep specs: expansion into runs, stable ids, errors that name the run."""

from __future__ import annotations

from pathlib import Path

import pytest

from flatwm.config import ConfigError
from flatwm.experiments import expand, load_spec

SPEC = {
    "name": "mini",
    "agent": "tdmpc2",
    "tasks": ["dmc/cartpole-swingup", "dmc/reacher-easy"],
    "seeds": [1, 2],
    "variants": [{"name": "base", "overrides": {"sam.rho": 0.0}}, {"name": "sam", "overrides": {"sam.rho": 2.5e-5}}],
    "grid": {"model_size": [1, 5]},
    "overrides": {"steps": 1000},
}


def test_expansion_is_the_full_product_with_stable_ids(tmp_path: Path) -> None:
    runs = expand(SPEC, tmp_path)
    assert len(runs) == 2 * 2 * 2 * 2
    assert len({r.id for r in runs}) == len(runs)
    cfgs = {r.id: r.config() for r in runs}
    assert {(c.task, c.seed, c.sam.rho, c.model_size, c.steps) for c in cfgs.values()} == {
        (t, s, rho, m, 1000) for t in SPEC["tasks"] for s in (1, 2) for rho in (0.0, 2.5e-5) for m in (1, 5)
    }
    # the same runs in another order keep their ids; another budget changes them
    shuffled = {**SPEC, "tasks": SPEC["tasks"][::-1], "seeds": [2, 1], "variants": SPEC["variants"][::-1]}
    assert {r.id for r in expand(shuffled, tmp_path / "elsewhere")} == {r.id for r in runs}
    longer = {**SPEC, "overrides": {"steps": 2000}}
    assert not {r.id for r in expand(longer, tmp_path)} & {r.id for r in runs}
    r = runs[0]
    assert r.run_dir == tmp_path / "mini" / "dmc-cartpole-swingup" / "base" / "model_size=1" / f"seed1-{r.id}"
    assert r.label() == "dmc/cartpole-swingup base model_size=1 seed=1"


def test_bad_specs_are_refused_naming_the_problem(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"run dmc/cartpole-swingup base .*unknown config key 'sam.rhoo'"):
        expand({**SPEC, "variants": [{"name": "base", "overrides": {"sam.rhoo": 0}}]}, tmp_path)
    with pytest.raises(ConfigError, match="'seeds' as a non-empty list"):
        expand({**SPEC, "seeds": 3}, tmp_path)
    with pytest.raises(ConfigError, match="unknown sweep spec keys"):
        expand({**SPEC, "taks": []}, tmp_path)
    with pytest.raises(ConfigError, match="variant names must be unique"):
        expand({**SPEC, "variants": [{"name": "a"}, {"name": "a"}]}, tmp_path)
    with pytest.raises(ConfigError, match="identical runs"):
        expand(
            {
                **SPEC,
                "variants": [
                    {"name": "a", "overrides": {"sam.rho": 0.0}},
                    {"name": "b", "overrides": {"sam.rho": 0.0}},
                ],
            },
            tmp_path,
        )
    with pytest.raises(FileNotFoundError, match="no sweep spec"):
        load_spec(tmp_path / "missing.yaml")


def test_shipped_specs_expand(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[2] / "experiments"
    specs = sorted(root.glob("*.yaml"))
    assert specs, "the repository ships sweep specs"
    for path in specs:
        assert expand(load_spec(path), tmp_path), path


def test_cli_dry_run_lists_runs_and_refuses_bad_specs(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from flatwm.cli import main

    spec = Path(__file__).resolve().parents[2] / "experiments" / "cpu-mini.yaml"
    assert main(["sweep", str(spec), "--dry-run", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "12 runs of sweep 'cpu-mini'" in out and out.count(" new ") == 12
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "name: bad\ntasks: [dmc/cartpole-swingup]\nseeds: [1]\nvariants: [{name: a, overrides: {sam.mode: half}}]\n"
    )
    assert main(["sweep", str(bad), "--dry-run"]) == 2
    assert "sam.mode must be one of" in capsys.readouterr().err


def test_committed_sweeps_keep_their_run_ids_when_a_key_is_added() -> None:
    """The studies' spec sweeps re-expand to the run directories they wrote (so they resume, and
    skip what is done), though keys came into the config after them; a key set away from its
    default gets an id of its own."""
    from flatwm.experiments.spec import NEUTRAL_DEFAULTS

    study = Path(__file__).parents[2] / "docs" / "results" / "offline-mechanism"
    for spec, runs in (
        ("spec-walker-3000.yaml", "offline-walker-3000"),
        ("spec-tiny-radii.yaml", "offline-tiny-radii"),
    ):
        expanded = expand(load_spec(study / spec), study / "runs")
        committed = {p.name for p in (study / "runs" / runs).rglob("seed*-*") if (p / "final.json").exists()}
        assert {r.run_dir.name for r in expanded} == committed and len(committed) >= 12
    assert NEUTRAL_DEFAULTS == {"final_eval_episodes": 0}
    base = expand(SPEC, Path("runs"))[0]
    changed = expand({**SPEC, "overrides": {**SPEC["overrides"], "final_eval_episodes": 3}}, Path("runs"))[0]
    assert base.id != changed.id
