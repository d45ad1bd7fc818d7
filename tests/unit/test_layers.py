"""The layers import downwards only: agents (and whatever they import) never reach the training layer."""

from __future__ import annotations

import ast
from pathlib import Path
from types import ModuleType

import pytest

import flatwm
from flatwm.agents import agent_module
from flatwm.train.loop import Trainer
from flatwm.train.run import trainer_for
from flatwm.train.stream import StreamTrainer

ROOT = Path(flatwm.__file__).parent


def module_file(name: str) -> Path | None:
    """The source file of the flatwm module ``name`` (dotted), or None if it is not one."""
    parts = name.split(".")
    if parts[0] != "flatwm":
        return None
    base = ROOT.joinpath(*parts[1:])
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def imported_modules(name: str, path: Path) -> set[str]:
    """Every module ``path`` imports (at any depth of its code, function bodies included)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            out.add(base)
            out.update(f"{base}.{alias.name}" for alias in node.names)  # a submodule imported by name
    return out


def reachable(start: list[str]) -> dict[str, str]:
    """Each flatwm module reachable by imports from ``start`` (parent packages included), with
    the module that first imports it."""
    seen: dict[str, str] = {}
    todo = [(name, "") for name in start]
    while todo:
        name, via = todo.pop()
        if name in seen or module_file(name) is None:
            continue
        seen[name] = via
        parents = [".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)]
        todo += [(m, name) for m in [*parents, *imported_modules(name, module_file(name))]]  # type: ignore[arg-type]
    return seen


def agent_modules() -> list[str]:
    return ["flatwm.agents"] + [
        f"flatwm.agents.{p.stem}" for p in (ROOT / "agents").glob("*.py") if p.stem != "__init__"
    ]


def test_the_walk_finds_what_a_module_imports() -> None:
    # the walk itself: the training layer reaches what it imports; imports inside functions count
    # (flatwm.agents.tdmpc2 imports flatwm.buffers only in replay())
    found = reachable(["flatwm.train.run"])
    assert {"flatwm", "flatwm.agents", "flatwm.train.loop", "flatwm.train.stream", "flatwm.config"} <= set(found)
    assert found["flatwm.train.stream"] == "flatwm.train.run"
    assert "flatwm.buffers.episodes" in reachable(["flatwm.agents.tdmpc2"])


def test_agents_never_import_the_training_layer() -> None:
    found = reachable(agent_modules())
    assert {"flatwm.agents.tdmpc2", "flatwm.agents.twister", "flatwm.rng", "flatwm.optim.sam"} <= set(found)
    training = {name: via for name, via in found.items() if name == "flatwm.train" or name.startswith("flatwm.train.")}
    assert not training, f"agents reach the training layer: {training} (module: imported by)"


def test_the_training_layer_builds_the_loop_an_agent_declares() -> None:
    assert trainer_for(agent_module("tdmpc2")) is Trainer and trainer_for(agent_module("twister")) is StreamTrainer
    odd = ModuleType("odd_agent")
    odd.LOOP = "batches"  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match=r"odd_agent declares LOOP='batches'; loops: episodes, stream"):
        trainer_for(odd)
