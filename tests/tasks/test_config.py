from __future__ import annotations

from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf.errors import ValidationError

from tests.conftest import compose_config
from vlmplan.config import ConfigError, validate
from vlmplan.tasks import task_ids

PLANNERS = ["ol", "cl", "cl_full", "cl_half", "cl_short", "cl_half_nws", "cl_short_nws"]
MODELS = [
    "oracle",
    "noisy_oracle",
    "smollm2",
    "gpt-4.1-mini",
    "gemini-2.5-flash",
    "llama-4-maverick",
    "litellm",
    "replay",
]


@pytest.mark.parametrize("task", task_ids())
def test_every_task_composes(task):
    cfg = compose_config([f"env={task}"])
    assert cfg.env.id == task
    validate(cfg)


def test_registered_tasks_match_config_group():
    conf = Path(__file__).resolve().parents[2] / "conf" / "env"
    assert task_ids() == sorted(p.stem for p in conf.glob("*.yaml"))
    assert len(task_ids()) >= 4


def _task_ids_with(tmp_path: Path, name: str, source: str) -> str:
    """The task ids a fresh process finds when the package's ``name`` (a path inside
    ``vlmplan/``) holds ``source``: in a copy of the package, first on the path, so the source
    tree that other test processes import at the same time never holds the probe."""
    import os
    import shutil
    import subprocess
    import sys

    import vlmplan

    copy = tmp_path / "vlmplan"
    shutil.copytree(
        Path(vlmplan.__file__).parent, copy, ignore=shutil.ignore_patterns("__pycache__")
    )
    (copy / name).write_text(source, encoding="utf-8")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    return subprocess.run(
        [sys.executable, "-c", "import vlmplan.tasks as t; print(t.__file__, t.task_ids())"],
        capture_output=True,
        text=True,
        check=True,
        cwd=tmp_path,
        env=env,
    ).stdout


PROBE_TASK = (
    "import dataclasses\n"
    "from vlmplan.tasks import register_task\n"
    "from vlmplan.tasks.catalog.cube_easy import CUBE_EASY\n"
    "register_task(dataclasses.replace(CUBE_EASY, id='zz_probe_task'))\n"
)


def test_a_new_task_module_is_found_without_listing_it(tmp_path):
    """A task is its module in the catalog folder (plus its config): nothing lists the task
    modules by hand."""
    found = _task_ids_with(tmp_path, "tasks/catalog/zz_probe.py", PROBE_TASK)
    assert found.startswith(str(tmp_path))  # the copy's package, not the source tree's
    assert "zz_probe_task" in found and "cube_easy" in found


def test_a_module_beside_the_catalog_is_not_a_task(tmp_path):
    """The tasks' shared modules are not tasks, whatever their name: only the catalog folder is
    searched, so a new shared module needs no entry in a deny-list."""
    found = _task_ids_with(tmp_path, "tasks/zz_shared.py", PROBE_TASK)
    assert found.startswith(str(tmp_path))
    assert "zz_probe_task" not in found and "cube_easy" in found


def test_the_task_modules_are_the_catalog_folder():
    import vlmplan.tasks.catalog
    from vlmplan.tasks import task_modules

    folder = Path(vlmplan.tasks.catalog.__file__).parent
    names = sorted(p.stem for p in folder.glob("*.py") if not p.stem.startswith("_"))
    assert task_modules() == [f"vlmplan.tasks.catalog.{n}" for n in names]
    assert {"cube_easy", "ycb_easy", "ycb_medium", "ycb_hard"} <= set(names)


@pytest.mark.parametrize("planner", PLANNERS)
def test_planner_presets_compose(planner):
    cfg = compose_config([f"planner={planner}"])
    assert cfg.planner.id == planner
    validate(cfg)


@pytest.mark.parametrize("model", MODELS)
def test_model_presets_exist(model):
    cfg = compose_config([f"model={model}"])
    assert cfg.model.id == model


def test_presets_set_horizon_and_warm_start():
    cfg = compose_config(["planner=cl_half_nws"])
    assert (cfg.planner._target_, cfg.planner.horizon, cfg.planner.warm_start) == (
        "vlmplan.planners.study.ClosedLoop",
        "half",
        False,
    )
    cfg = compose_config(["planner=cl_half_nws", "horizon=short", "warm_start=on"])
    assert (cfg.planner.horizon, cfg.planner.warm_start) == ("short", True)
    cfg = compose_config(["planner=cl", "planner.horizon=3"])
    assert cfg.planner.horizon == 3
    validate(cfg)


def test_wrong_type_fails_at_composition_naming_the_key():
    with pytest.raises((ValidationError, ConfigCompositionException)) as err:
        compose_config(["trials=many"])
    assert "trials" in str(err.value) or "trials" in str(err.value.__cause__)


def test_unknown_key_fails_at_composition():
    with pytest.raises(ConfigCompositionException) as err:
        compose_config(["planner.horizn=3"])
    assert "horizn" in str(err.value) or "horizn" in str(err.value.__cause__)


def test_unknown_task_option_lists_known():
    with pytest.raises(ConfigCompositionException) as err:
        compose_config(["env=cube_hard"])
    assert "cube_easy" in str(err.value)


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("trials=0", "trials"),
        ("trials=51", "trials"),
        ("trial_workers=0", "trial_workers"),
        ("planner.horizon=0", "planner.horizon"),
        ("planner.horizon=long", "planner.horizon"),
        ("env.id=nowhere", "env.id"),
        ("planner.budget=0", "planner.budget"),
    ],
)
def test_out_of_range_values_fail_validation_with_key_and_allowed(override, key):
    cfg = compose_config([override])
    with pytest.raises(ConfigError) as err:
        validate(cfg)
    assert key in str(err.value)
    assert "allowed" in str(err.value) or "at least" in str(err.value)
