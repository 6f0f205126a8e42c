"""The layers' import rules, as ``vlmplan/layers.py`` writes them: every module of vlmplan and
analysis is in a layer, every import of every module is one its layer may make, the layers the
analysis reads load no simulator, and docs/architecture.md shows the table as it is in code."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from vlmplan import layers
from vlmplan.layers import LAYERS, SIMULATORS, Layer, UnplacedModuleError, layer_of

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vlmplan", "analysis")

# The breaks the table states a rule for that the code does not keep yet: (module, what it
# imports, or "conf/" for reading the config folder) -> why, and who removes it. Empty it.
KNOWN_BREAKS: dict[tuple[str, str], str] = {}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules() -> dict[str, Path]:
    """Every module of vlmplan and analysis, by dotted name."""
    paths = (p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py")))
    return {module_name(p): p for p in paths if "__pycache__" not in p.parts}


MODULES = project_modules()


def imported_modules(path: Path, root: Path = ROOT) -> set[str]:
    """Every module a file imports, wherever (top level, functions, TYPE_CHECKING blocks); its
    package is its folder's, from ``root``."""
    package = ".".join(path.relative_to(root).with_suffix("").parts[:-1])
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


def project_module(name: str) -> str | None:
    """The project module an imported name is, or is in (``vlmplan.tasks.spec.TaskSpec`` ->
    ``vlmplan.tasks.spec``); None for a name outside vlmplan and analysis."""
    if name.split(".")[0] not in PACKAGES:
        return None
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        if ".".join(parts[:end]) in MODULES:
            return ".".join(parts[:end])
    raise AssertionError(f"{name!r} is imported but is no module of {PACKAGES}")


def breaks_of(module: str, path: Path, root: Path = ROOT) -> set[tuple[str, str]]:
    """(module, imported module) for each import of ``path`` that its layer may not make."""
    found = {other for name in imported_modules(path, root) if (other := project_module(name))}
    return {(module, other) for other in found if not layers.may_import(module, other)}


def placed(module: str) -> Layer | None:
    """The module's layer, or None where the table has none (test_every_module_is_in_a_layer
    fails then)."""
    try:
        return layer_of(module)
    except UnplacedModuleError:
        return None


def reads_config(path: Path) -> bool:
    """Whether the module names Hydra's config folder: a string ``conf`` or ending ``/conf``."""
    return any(
        isinstance(node, ast.Constant)
        and isinstance(node.value, str)
        and (node.value == "conf" or node.value.endswith("/conf"))
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8")))
    )


def test_every_module_is_in_a_layer():
    unplaced = [module for module in MODULES if placed(module) is None]
    assert not unplaced, f"no layer of vlmplan/layers.py holds {unplaced}"


def test_every_module_the_table_names_exists():
    named = [m for layer in LAYERS for m in (*layer.modules, *layer.packages)]
    assert sorted(set(named)) == sorted(named), "a module is in two layers"
    missing = [m for m in named if not any(n == m or n.startswith(m + ".") for n in MODULES)]
    assert missing == []


def test_a_layer_may_import_only_layers_below_it():
    below: set[str] = set()
    for layer in LAYERS:
        assert set(layer.may_import) <= below, f"{layer.name} imports a layer above it"
        below.add(layer.name)
    assert len(below) == len(LAYERS)


@pytest.mark.parametrize("layer", LAYERS, ids=lambda layer: layer.name)
def test_a_layer_imports_only_what_its_row_allows(layer: Layer):
    bad = []
    for module, path in MODULES.items():
        if placed(module) is layer:
            bad += [
                f"{path.relative_to(ROOT)} imports {other} (layer {layer_of(other).name}; "
                f"{layer.name} may import {', '.join(layer.may_import) or 'nothing'})"
                for _, other in sorted(breaks_of(module, path))
                if (module, other) not in KNOWN_BREAKS
            ]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(
    "layer", [la for la in LAYERS if la.simulator_free], ids=lambda layer: layer.name
)
def test_a_simulator_free_layer_imports_no_simulator(layer: Layer):
    bad = [
        f"{path.relative_to(ROOT)} imports {name}"
        for module, path in MODULES.items()
        if placed(module) is layer
        for name in sorted(imported_modules(path))
        if name.split(".")[0] in SIMULATORS
    ]
    assert not bad, "\n".join(bad)


def test_only_the_commands_read_the_config_folder():
    bad = [
        str(path.relative_to(ROOT))
        for module, path in MODULES.items()
        if (layer := placed(module)) is not None
        and not layer.reads_config
        and reads_config(path)
        and (module, "conf/") not in KNOWN_BREAKS
    ]
    assert not bad, f"these read conf/: {bad}"


def test_every_known_break_is_still_there():
    """A break that is fixed leaves KNOWN_BREAKS (so the list only shrinks to empty)."""
    present = {b for module, path in MODULES.items() for b in breaks_of(module, path)}
    present |= {(m, "conf/") for m, path in MODULES.items() if reads_config(path)}
    assert [b for b in KNOWN_BREAKS if b not in present] == []


def test_the_rules_see_relative_lazy_and_type_checking_imports(tmp_path):
    """The checker itself: it must not miss an import because of how it is written. (The probe
    is read as ``vlmplan.models._layer_probe`` from a folder of the test's own: the source tree,
    which other test processes import and digest at the same time, never holds it.)"""
    probe = tmp_path / "vlmplan" / "models" / "_layer_probe.py"
    probe.parent.mkdir(parents=True)
    probe.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from vlmplan.motion.executor import MotionExecutor\n"
        "def f():\n    from ..planning import loop\n    from .. import run\n",
        encoding="utf-8",
    )
    found = imported_modules(probe, tmp_path)
    breaks = breaks_of("vlmplan.models._layer_probe", probe, tmp_path)
    assert {"vlmplan.motion.executor", "vlmplan.planning.loop", "vlmplan.run"} <= found
    assert {other for _, other in breaks} == {
        "vlmplan.motion.executor",
        "vlmplan.planning",
        "vlmplan.planning.loop",
        "vlmplan.run",
    }


def test_a_module_placed_one_by_one_overrides_its_folder():
    assert layer_of("vlmplan.tasks.show").name == "commands"
    assert layer_of("vlmplan.tasks.scene").name == "tasks"
    assert layer_of("vlmplan.tasks.catalog.cube_easy").name == "tasks"
    assert not layers.may_import("vlmplan.tasks.scene", "vlmplan.render")
    assert layers.may_import("vlmplan.show", "vlmplan.render")
    with pytest.raises(UnplacedModuleError, match="vlmplan.nowhere"):
        layer_of("vlmplan.nowhere")


ANALYSIS = sorted(p.stem for p in (ROOT / "analysis").glob("*.py") if p.stem != "__init__")


def test_importing_any_analysis_module_loads_no_simulator():
    """Nor any module of a layer the analysis may import (shared, planners, storage, store)."""
    simulator_free = sorted(
        m for m in MODULES if (layer := placed(m)) is not None and layer.simulator_free
    )
    code = (
        "import importlib, sys\n"
        f"for name in {simulator_free!r}:\n"
        "    importlib.import_module(name)\n"
        f"loaded = sorted(m for m in {(*SIMULATORS, 'vlmplan.motion', 'vlmplan.tasks.scene')!r}"
        " if m in sys.modules)\n"
        "print(','.join(loaded))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"importing analysis loaded {out.stdout.strip()}"
    assert len(ANALYSIS) >= 10 and {f"analysis.{a}" for a in ANALYSIS} <= set(simulator_free)


def test_the_page_shows_the_table():
    page = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    assert page.count(layers.BEGIN) == 1 and page.count(layers.END) == 1, (
        "docs/architecture.md needs the two markers: then python -m vlmplan.layers --write-docs"
    )
    shown = page.split(layers.BEGIN)[1].split(layers.END)[0]
    assert shown == f"\n{layers.markdown()}\n", "run python -m vlmplan.layers --write-docs"


def test_writing_the_docs_changes_only_the_text_between_the_markers():
    page = f"# Title\n\nbefore\n{layers.BEGIN}\nold table\n{layers.END}\nafter\n"
    written = layers.with_table(page)
    assert (
        written == f"# Title\n\nbefore\n{layers.BEGIN}\n{layers.markdown()}\n{layers.END}\nafter\n"
    )
    assert layers.with_table(written) == written
    for broken in ("no markers", f"{layers.END}\n{layers.BEGIN}", f"{layers.BEGIN}{layers.BEGIN}"):
        with pytest.raises(ValueError, match="needs one"):
            layers.with_table(broken)


def test_the_table_renders_every_layer_and_module():
    table = layers.markdown()
    for layer in LAYERS:
        assert f"| `{layer.name}` |" in table
        for name in layer.modules:
            assert name.replace(".", "/") in table


def test_the_command_prints_the_table(capsys):
    assert layers.main([]) == 0
    assert capsys.readouterr().out == layers.markdown() + "\n"
