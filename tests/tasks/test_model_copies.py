"""A closed scene's model copy serves the next scene of its task (ModelCopies): equal to the
compiled model in every field, whatever the last scene's collision checks switched, and the
motion on it bit for bit what a fresh copy gives."""

from __future__ import annotations

import numpy as np
import pytest

from vlmplan.motion.executor import MotionExecutor
from vlmplan.tasks import get_task
from vlmplan.tasks.sampling import initial_condition
from vlmplan.tasks.scene import MODEL_COPIES, Scene, compiled_model


def _array_fields(model) -> dict[str, np.ndarray]:
    out = {}
    for name in dir(model):
        if name.startswith("_"):
            continue
        try:
            value = getattr(model, name)
        except Exception:  # noqa: BLE001 (properties MuJoCo refuses to read)
            continue
        if isinstance(value, np.ndarray):
            out[name] = value
    return out


def _assert_equal_models(model, source) -> None:
    fields, expected = _array_fields(model), _array_fields(source)
    assert fields.keys() == expected.keys() and len(fields) > 100
    differ = [n for n in fields if not np.array_equal(fields[n], expected[n], equal_nan=True)]
    assert not differ, differ


def _pick_and_place(scene: Scene) -> tuple[bytes, list[tuple[bool, str, float]]]:
    """Two actions on initial condition 0 (collision checks, sweeps, the release): the final
    joint positions' bytes and each action's outcome."""
    executor = MotionExecutor(scene)
    scene.reset(initial_condition(scene.task, 0).as_dict())
    executor.reset()
    name = scene.task.objects[0].name
    rec = scene.task.receptacles[-1]
    outcomes = []
    for outcome in (executor.pick(name), executor.place(name, rec.center[0], rec.center[1], 0.3)):
        outcomes.append((outcome.success, outcome.feedback, outcome.robot_s))
    return scene.data.qpos.tobytes(), outcomes


@pytest.fixture(autouse=True)
def _empty_pool():
    MODEL_COPIES.clear()
    yield
    MODEL_COPIES.clear()


def test_a_closed_scenes_copy_serves_the_next_scene_of_its_task_equal_to_the_compiled_model():
    task = get_task("ycb_medium")
    first = Scene(task)
    model = first.model
    made = MODEL_COPIES.made
    _pick_and_place(first)
    # what a check that stopped half-way would leave behind
    model.geom_margin[:] = 0.5
    model.body_contype[:] = 0
    first.close()
    assert not hasattr(first, "model")

    second = Scene(task)
    assert second.model is model and MODEL_COPIES.made == made  # taken, not made
    _assert_equal_models(second.model, compiled_model(task))
    third = Scene(task)  # the second still has it: a copy of its own
    assert third.model is not model and MODEL_COPIES.made == made + 1


def test_the_motion_on_a_reused_copy_is_bit_for_bit_a_fresh_copys():
    task = get_task("ycb_easy")
    fresh = Scene(task)
    expected = _pick_and_place(fresh)
    model = fresh.model
    fresh.close()
    reused = Scene(task)
    assert reused.model is model
    assert _pick_and_place(reused) == expected
    assert expected[1][0][0]  # the pick succeeded: the checks ran on a moving arm


def test_asking_for_another_task_lets_the_kept_copies_go():
    easy, hard = get_task("cube_easy"), get_task("ycb_easy")
    scene = Scene(easy)
    model = scene.model
    scene.close()
    other = Scene(hard)
    other.close()
    again = Scene(easy)
    assert again.model is not model  # the pool held ycb_easy's copy only
    _assert_equal_models(again.model, compiled_model(easy))


def test_a_jobs_scenes_take_the_copies_the_jobs_before_it_of_the_task_gave_back(tmp_path):
    """Jobs of one task one after another in a process (a sweep's basic-launcher or joblib
    worker): the second job's scene takes the copy the first gave back."""
    from tests.conftest import compose_config
    from tests.fakeserver import FakeServer
    from tests.reliability.test_long_run import plan_for
    from vlmplan.run import run_scenario

    ran, made = [], MODEL_COPIES.made
    with FakeServer(plan_for) as server:
        for planner in ("ol", "cl_short"):
            cfg = compose_config(
                ["env=cube_easy", "model=litellm", "model.name=openai/test-model",
                 f"model.api_base={server.url}/v1", f"planner={planner}", "trials=2",
                 "trial_workers=1", "tracking.enabled=false", "cache.enabled=false",
                 f"cache.dir={tmp_path / 'cache'}"]
            )  # fmt: skip
            ran.append(len(run_scenario(cfg, tmp_path / planner).records))
            assert MODEL_COPIES.made == made + 1, planner  # made by the first job only
    assert ran == [2, 2]
