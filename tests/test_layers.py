"""The layers import downward only, read from the source (imports inside functions too).

  eval  ->  agent_mpo  ->  goalcycle_suite  (tasks -> arenas, bots -> rules;
                                               bots.replay -> recording)

goalcycle_suite never imports agent_mpo or eval; agent_mpo never imports eval; the pure
rules (goalcycle_suite.rules) import neither MuJoCo nor anything of the suite above them,
and arenas and bots do not import the task. The task does not import recording/ (the
replay co-player, goalcycle_suite.bots.replay, reads recordings), and recording/ imports
neither the task nor the bots (it reads any environment's task through its API).
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def imported_modules(path: pathlib.Path) -> set[str]:
    """Every module an `import` or `from ... import` in the file names (absolute form)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the file's package
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            names.add(module)
            names.update(f"{module}.{alias.name}" for alias in node.names)
    return names


def modules_of(folder: str) -> list[pathlib.Path]:
    paths = sorted((ROOT / folder).rglob("*.py"))
    assert paths, folder
    return paths


def offending(folder: str, forbidden: tuple[str, ...]) -> list[str]:
    return [f"{path.relative_to(ROOT)} imports {name}"
            for path in modules_of(folder) for name in sorted(imported_modules(path))
            if any(name == f or name.startswith(f + ".") for f in forbidden)]


@pytest.mark.parametrize("folder,forbidden", [
    ("goalcycle_suite", ("agent_mpo", "eval")),
    ("agent_mpo", ("eval",)),
    ("goalcycle_suite/rules", ("mujoco", "dm_control", "goalcycle_suite.tasks",
                               "goalcycle_suite.arenas", "goalcycle_suite.bots",
                               "goalcycle_suite.environment", "goalcycle_suite.recording",
                               "goalcycle_suite.viewing")),
    ("goalcycle_suite/arenas", ("goalcycle_suite.tasks",)),
    ("goalcycle_suite/bots", ("goalcycle_suite.tasks",)),
    ("goalcycle_suite/tasks", ("goalcycle_suite.recording",)),
    ("goalcycle_suite/recording", ("goalcycle_suite.tasks", "goalcycle_suite.bots")),
    # A browser trial describes its world (goalcycle_suite.world), never the viewer's.
    ("goalcycle_suite/study", ("goalcycle_suite.viewing",)),
])
def test_no_module_imports_a_layer_above_it(folder, forbidden):
    assert offending(folder, forbidden) == []


def test_the_scan_sees_imports_inside_functions(tmp_path, monkeypatch):
    """The check would catch a lazy upward import (the form the rule is easiest to break in)."""
    module = ROOT / "goalcycle_suite" / "rules" / "game.py"
    source = module.read_text() + "\n\ndef _late():\n    from goalcycle_suite.tasks import goalcycle\n"
    copy = tmp_path / "goalcycle_suite" / "rules" / "game.py"
    copy.parent.mkdir(parents=True)
    copy.write_text(source)
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    assert offending("goalcycle_suite/rules", ("goalcycle_suite.tasks",)) == [
        "goalcycle_suite/rules/game.py imports goalcycle_suite.tasks",
        "goalcycle_suite/rules/game.py imports goalcycle_suite.tasks.goalcycle"]
