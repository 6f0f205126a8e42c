"""The layers of vlmplan and analysis, written once: the modules each layer holds and the layers
it may import.

``tests/test_layers.py`` checks every import of every module (top level, in functions, in
``TYPE_CHECKING`` blocks) against this table and fails on a module the table does not place;
``docs/architecture.md`` shows the table as :func:`markdown` renders it, between the two marker
comments that ``python -m vlmplan.layers --write-docs`` rewrites.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

BEGIN = "<!-- layers:begin -->"
END = "<!-- layers:end -->"
DOCS_PAGE = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"
SIMULATORS = ("mujoco", "robosuite", "torch", "pytorch_kinematics")


@dataclass(frozen=True)
class Layer:
    """One row of the table. A layer imports its own modules and those of ``may_import``."""

    name: str
    holds: str  # what the layer is, in a few words
    modules: tuple[str, ...] = ()  # placed one by one (a package named here is its __init__)
    packages: tuple[str, ...] = ()  # placed whole: the package and every module under it
    may_import: tuple[str, ...] = ()  # the layers below it whose modules it may import
    simulator_free: bool = False  # imports none of SIMULATORS, anywhere: the analysis reads it
    reads_config: bool = False  # may read Hydra's config folder, conf/


LAYERS: tuple[Layer, ...] = (  # bottom up: a layer may import only layers listed before it
    Layer(
        "shared",
        "the shared values: records, parsing, metrics, text, URIs and credentials, the "
        "registry, once and the writer thread, provenance, PNG files, the storyboard, the user's cache folder",
        modules=(
            "vlmplan",
            "vlmplan.concurrency",
            "vlmplan.credentials",
            "vlmplan.failures",
            "vlmplan.gl",
            "vlmplan.layers",
            "vlmplan.metrics",
            "vlmplan.parsing",
            "vlmplan.planner_spec",
            "vlmplan.plugins",
            "vlmplan.png",
            "vlmplan.provenance",
            "vlmplan.records",
            "vlmplan.registry",
            "vlmplan.storyboard",
            "vlmplan.study_view",
            "vlmplan.text",
            "vlmplan.trial_page",
            "vlmplan.uris",
            "vlmplan.user_cache",
        ),
        simulator_free=True,
    ),
    Layer(
        "planners",
        "the planner objects: horizon, label, key part, templates, when to replan and stop",
        packages=("vlmplan.planners",),
        may_import=("shared",),
        simulator_free=True,
    ),
    Layer(
        "storage",
        "the one retry loop, the SQLite tables (response cache, first answers), the file locks",
        modules=("vlmplan.retry", "vlmplan.sqlite_table", "vlmplan.locks"),
        may_import=("shared",),
        simulator_free=True,
    ),
    Layer(
        "store",
        "the MLflow store: its URI, run <-> record, the records' download",
        modules=("vlmplan.store",),
        may_import=("shared", "storage"),
        simulator_free=True,
    ),
    Layer(
        "tasks",
        "specs, rules, scene, state text, looks, the shipped initial conditions; the catalog",
        packages=("vlmplan.tasks",),
        may_import=("shared",),
    ),
    Layer(
        "scenario",
        "what a composed config measures: its key and labels",
        modules=("vlmplan.scenario",),
        may_import=("shared", "planners", "tasks"),
    ),
    Layer(
        "models",
        "planner models: LLMs, local, oracle, replay; the response cache",
        packages=("vlmplan.models",),
        may_import=("shared", "planners", "storage", "store", "tasks"),
    ),
    Layer(
        "motion",
        "IK, timing, collision, the executor, the planners' sandbox",
        packages=("vlmplan.motion",),
        may_import=("shared", "tasks"),
    ),
    Layer(
        "render",
        "the two views, one GL thread per task",
        modules=("vlmplan.render",),
        may_import=("shared", "tasks"),
    ),
    Layer(
        "conditions",
        "drawing the initial conditions (each object must pass a real pick)",
        modules=("vlmplan.conditions",),
        may_import=("shared", "tasks", "motion"),
    ),
    Layer(
        "planning",
        "the trial loop, prompts, asking, OL -> CL pairing",
        packages=("vlmplan.planning",),
        may_import=(
            "shared",
            "planners",
            "storage",
            "tasks",
            "scenario",
            "models",
            "motion",
            "render",
            "conditions",
        ),
    ),
    Layer(
        "job",
        "a job's MLflow runs (and the recorder process that writes them), its output folder "
        "and the jobs running beside it",
        modules=("vlmplan.tracking", "vlmplan.recorder", "vlmplan.jobdir", "vlmplan.lanes"),
        may_import=("shared", "planners", "storage", "store", "scenario"),
    ),
    Layer(
        "commands",
        "the config schema, the plug-ins, the job's spine and the commands (python -m "
        "vlmplan, vlmplan.show and its README name vlmplan.tasks.show)",
        modules=(
            "vlmplan.__main__",
            "vlmplan.budget",
            "vlmplan.estimate",
            "vlmplan.estimate_inputs",
            "vlmplan.config",
            "vlmplan.run",
            "vlmplan.show",
            "vlmplan.tasks.show",
        ),
        may_import=(
            "shared",
            "planners",
            "storage",
            "store",
            "tasks",
            "scenario",
            "models",
            "motion",
            "render",
            "conditions",
            "planning",
            "job",
        ),
        reads_config=True,
    ),
    Layer(
        "analysis",
        "summary, tables, figures, statistics, the report: pure functions over DataFrames",
        packages=("analysis",),
        may_import=("shared", "planners", "storage", "store"),
        simulator_free=True,
    ),
)
BY_NAME = {layer.name: layer for layer in LAYERS}


class UnplacedModuleError(LookupError):
    """A module of vlmplan or analysis that no layer of the table holds."""


def layer_of(module: str) -> Layer:
    """The layer holding ``module`` (a dotted name): a module placed one by one, else the
    innermost package placed whole that contains it."""
    for layer in LAYERS:
        if module in layer.modules:
            return layer
    parts = module.split(".")
    for end in range(len(parts), 0, -1):
        package = ".".join(parts[:end])
        for layer in LAYERS:
            if package in layer.packages:
                return layer
    raise UnplacedModuleError(
        f"module {module!r} is in no layer: place it in vlmplan/layers.py (layers: "
        f"{', '.join(BY_NAME)})"
    )


def may_import(importer: str, imported: str) -> bool:
    """Whether module ``importer`` may import module ``imported`` under the table."""
    own, other = layer_of(importer), layer_of(imported)
    return other is own or other.name in own.may_import


def _entries(layer: Layer) -> str:
    def path(name: str, package: bool) -> str:
        folder = name.replace(".", "/")
        if package:
            return f"`{folder}/`"
        return f"`{folder}/__init__.py`" if "." not in name else f"`{folder}.py`"

    return ", ".join(
        [path(m, False) for m in layer.modules] + [path(p, True) for p in layer.packages]
    )


def markdown() -> str:
    """The table as docs/architecture.md shows it (between :data:`BEGIN` and :data:`END`)."""
    rows = [
        "| layer | holds | modules | may import |",
        "|---|---|---|---|",
    ]
    for layer in LAYERS:
        allowed = ", ".join(f"`{n}`" for n in layer.may_import) or "nothing of the project's"
        rows.append(f"| `{layer.name}` | {layer.holds} | {_entries(layer)} | {allowed} |")
    free = ", ".join(f"`{layer.name}`" for layer in LAYERS if layer.simulator_free)
    readers = ", ".join(f"`{layer.name}`" for layer in LAYERS if layer.reads_config)
    simulators = ", ".join(f"`{s}`" for s in SIMULATORS)
    return "\n".join(
        [
            *rows,
            "",
            "A module imports modules of its own layer and of the layers its row names, nothing "
            "else; a folder (`.../`) takes every module under it, and a module placed one by "
            "one overrides its folder's layer.",
            f"No module of {free} imports {simulators} (the analysis runs without a simulator). "
            f"Only the modules of {readers} read the Hydra config folder `conf/`.",
        ]
    )


def with_table(page: str) -> str:
    """``page`` with the text between the two markers replaced by :func:`markdown`."""
    if page.count(BEGIN) != 1 or page.count(END) != 1 or page.index(BEGIN) > page.index(END):
        raise ValueError(f"the page needs one {BEGIN} and, after it, one {END}")
    head, rest = page.split(BEGIN)
    _, tail = rest.split(END)
    return f"{head}{BEGIN}\n{markdown()}\n{END}{tail}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m vlmplan.layers", description="Print the layer table as Markdown."
    )
    parser.add_argument(
        "--write-docs",
        action="store_true",
        help=f"rewrite the table between {BEGIN} and {END} in {DOCS_PAGE.name}",
    )
    args = parser.parse_args(argv)
    if not args.write_docs:
        print(markdown())
        return 0
    try:
        DOCS_PAGE.write_text(with_table(DOCS_PAGE.read_text(encoding="utf-8")), encoding="utf-8")
    except ValueError as err:
        print(f"error: {DOCS_PAGE}: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
