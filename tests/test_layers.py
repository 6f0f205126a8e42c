"""The layers' import rules (docs/architecture.md): tasks and models know nothing of the motion
stack, the motion stack nothing of planning or models, and the analysis no simulator."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(path: Path) -> set[str]:
    """Every module a file imports, wherever (top level, functions, TYPE_CHECKING blocks)."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            out.add(module)
            out.update(f"{module}.{alias.name}" for alias in node.names)
    return out


RULES = {  # the package -> what none of its modules may import
    "vlmplan/tasks": ("vlmplan.motion", "vlmplan.planning", "vlmplan.models", "vlmplan.run"),
    "vlmplan/models": ("vlmplan.motion", "vlmplan.planning", "vlmplan.run"),
    "vlmplan/motion": ("vlmplan.planning", "vlmplan.models", "vlmplan.run", "vlmplan.conditions"),
}


@pytest.mark.parametrize("package", sorted(RULES))
def test_a_layer_imports_nothing_from_the_layers_above(package):
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for module in imported_modules(path):
            if any(module == f or module.startswith(f + ".") for f in RULES[package]):
                bad.append(f"{path.relative_to(ROOT)} imports {module}")
    assert not bad, "\n".join(bad)


def test_the_rules_see_relative_lazy_and_type_checking_imports(tmp_path):
    """The checker itself: it must not miss an import because of how it is written."""
    pkg = ROOT / "vlmplan" / "models"
    probe = pkg / "_layer_probe.py"
    probe.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from vlmplan.motion.executor import MotionExecutor\n"
        "def f():\n    from ..motion import sandbox\n",
        encoding="utf-8",
    )
    try:
        found = imported_modules(probe)
    finally:
        probe.unlink()
    assert "vlmplan.motion.executor" in found and "vlmplan.motion.sandbox" in found


ANALYSIS = sorted(p.stem for p in (ROOT / "analysis").glob("*.py") if p.stem != "__init__")


def test_importing_any_analysis_module_loads_no_simulator():
    code = (
        "import importlib, sys\n"
        f"for name in {ANALYSIS!r}:\n"
        "    importlib.import_module('analysis.' + name)\n"
        "loaded = sorted(m for m in ('mujoco', 'robosuite', 'torch', 'pytorch_kinematics',"
        " 'vlmplan.motion', 'vlmplan.tasks.scene') if m in sys.modules)\n"
        "print(','.join(loaded))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "", f"importing analysis loaded {out.stdout.strip()}"
    assert len(ANALYSIS) >= 10
