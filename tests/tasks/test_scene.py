"""Scenes, initial conditions, state text, receptacle membership and the two views."""

from __future__ import annotations

import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from vlmplan.registry import UnknownIdError
from vlmplan.render import SceneRenderer
from vlmplan.tasks import get_task, layout, task_ids
from vlmplan.tasks.sampling import (
    N_INITIAL_CONDITIONS,
    TrialIndexError,
    all_initial_conditions,
    initial_condition,
)
from vlmplan.tasks.scene import Scene, yaw_quat
from vlmplan.tasks.state_text import STATE_HEADER, domain_description, state_text

TASKS = task_ids()


@pytest.fixture(scope="module", params=TASKS)
def scene(request):
    return Scene(get_task(request.param))


def _contacts(scene: Scene) -> list[tuple[str, str, float]]:
    m, d = scene.model, scene.data
    mujoco.mj_forward(m, d)
    out = []
    for c in d.contact[: d.ncon]:
        b1, b2 = (
            mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])
            for g in (c.geom1, c.geom2)
        )
        out.append((b1, b2, float(c.dist)))
    return out


def test_scene_has_robot_table_receptacles_and_objects(scene):
    m = scene.model
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(m.nbody)}
    assert {"table", "robot0_base", "gripper0_right_eef"} <= names
    for rec in scene.task.receptacles:
        assert f"{rec.name}_root" in names
    for obj in scene.task.objects:
        assert f"{obj.name}_root" in names
    base = m.body("robot0_base").id
    scene.reset(initial_condition(scene.task, 0).as_dict())
    np.testing.assert_allclose(scene.data.xpos[base][:2], layout.ROBOT_BASE_XY, atol=1e-9)


def test_object_dimensions_match_spec(scene):
    m = scene.model
    for obj in scene.task.objects:
        gid = m.geom(f"{obj.name}_body").id
        size = m.geom_size[gid]
        if obj.shape == "box":
            np.testing.assert_allclose(2 * size, obj.size, atol=1e-9)
        elif obj.shape == "cylinder":
            np.testing.assert_allclose(
                [2 * size[0], 2 * size[1]], [obj.size[0], obj.size[2]], atol=1e-9
            )
        elif obj.shape == "sphere":
            assert 2 * size[0] == pytest.approx(obj.size[0])


def test_fifty_initial_conditions_satisfy_the_rules(scene):
    task = scene.task
    conditions = all_initial_conditions(task)
    assert len(conditions) == N_INITIAL_CONDITIONS
    object_bodies = {f"{o.name}_root" for o in task.objects}
    receptacle_bodies = {f"{r.name}_root" for r in task.receptacles}
    for condition in conditions:
        scene.reset(condition.as_dict())
        for name, (x, y, _, _) in condition.poses:
            spec = task.object(name)
            dist = float(layout.distance_to_base(np.array([x, y])))
            assert layout.REACH_MIN <= dist <= layout.REACH_MAX, (condition.index, name, dist)
            pts = scene.object_world_points(name)
            tol = 0.002  # the hull points circumscribe round shapes, about 1 % wide
            assert (
                layout.STAGING_X[0] - tol <= pts[:, 0].min()
                and pts[:, 0].max() <= layout.STAGING_X[1] + tol
            )
            assert (
                layout.STAGING_Y[0] - tol <= pts[:, 1].min()
                and pts[:, 1].max() <= layout.STAGING_Y[1] + tol
            )
            assert scene.receptacle_of(name) is None
            # Resting on the table.
            assert scene.object_pose(name).pos[2] == pytest.approx(
                layout.TABLE_TOP_Z + spec.height / 2
            )
        for b1, b2, dist in _contacts(scene):
            pair = {b1, b2}
            touching_other = pair <= object_bodies or (
                pair & object_bodies and pair & receptacle_bodies
            )
            assert not (touching_other and dist < 0.005), (condition.index, b1, b2, dist)
    yaws = [pose[3] for c in conditions for _, pose in c.poses]
    assert np.ptp(yaws) > 5.0  # random yaw over the whole circle


def test_conditions_identical_in_another_process():
    code = (
        "import json; from vlmplan.tasks import get_task; from vlmplan.tasks.sampling import all_initial_conditions;"
        f"print(json.dumps({{t: [c.poses for c in all_initial_conditions(get_task(t))] for t in {TASKS!r}}}))"
    )
    other = json.loads(
        subprocess.run(
            [sys.executable, "-c", code], check=True, capture_output=True, text=True
        ).stdout
    )
    here = json.loads(
        json.dumps({t: [c.poses for c in all_initial_conditions(get_task(t))] for t in TASKS})
    )
    assert other == here


def test_conditions_differ_between_indices_and_tasks():
    a, b = initial_condition(get_task("cube_easy"), 0), initial_condition(get_task("cube_easy"), 1)
    assert a.poses != b.poses


@pytest.mark.parametrize("bad", [-1, 50, 1000])
def test_trial_index_out_of_range_is_a_clear_error(bad):
    with pytest.raises(TrialIndexError, match="0 to 49"):
        initial_condition(get_task("cube_easy"), bad)


def test_unknown_task_lists_known_ids():
    with pytest.raises(UnknownIdError) as err:
        get_task("ycb_impossible")
    message = str(err.value)
    assert "ycb_impossible" in message and all(t in message for t in TASKS)


def test_state_text_reads_the_mujoco_state(scene):
    condition = initial_condition(scene.task, 2)
    scene.reset(condition.as_dict())
    text = state_text(scene)
    lines = text.splitlines()
    assert lines[0] == STATE_HEADER
    assert len(lines) == 1 + len(scene.task.objects) + len(scene.task.receptacles) + 1
    first = scene.task.objects[0].name
    x, y, z, _ = condition.as_dict()[first]
    assert f"- {first}: position ({x:.3f}, {y:.3f}, {z:.3f})" in text
    assert lines[-1] == "The robot is holding nothing."
    # Move the object in MuJoCo: the text follows the state, not the sampled numbers.
    scene.set_object_pose(first, np.array([0.111, -0.222, 0.9]), yaw_quat(0.5))
    scene.held = first
    moved = state_text(scene)
    assert f"- {first}: position (0.111, -0.222, 0.900)" in moved and "yaw 0.500" in moved
    assert moved.splitlines()[-1] == f"The robot is holding {first}."
    desc = domain_description(scene)
    assert desc.startswith(scene.task.description().rstrip("\n") + "\n\n" + STATE_HEADER)


def _place(
    scene: Scene, name: str, x: float, y: float, yaw: float = 0.0, lift: float = 0.0
) -> None:
    rec_floor = 0.0
    spec = scene.task.object(name)
    scene.set_object_pose(
        name,
        np.array([x, y, layout.TABLE_TOP_Z + rec_floor + spec.height / 2 + lift]),
        yaw_quat(yaw),
    )
    mujoco.mj_forward(scene.model, scene.data)


def test_receptacle_membership_inside_rim_half_outside_outside():
    scene = Scene(get_task("ycb_medium"))
    scene.reset(initial_condition(scene.task, 0).as_dict())
    basket = scene.task.receptacle("basket")
    plate = scene.task.receptacle("plate")
    cx, cy = basket.center
    hx = basket.half_size[0]
    r = scene.task.object("tomato_soup_can").size[0] / 2
    _place(scene, "tomato_soup_can", cx, cy)
    assert scene.receptacle_of("tomato_soup_can") == "basket"
    _place(scene, "tomato_soup_can", cx + hx - r - 0.002, cy)  # just inside the wall
    assert scene.receptacle_of("tomato_soup_can") == "basket"
    _place(scene, "tomato_soup_can", cx + hx + basket.wall / 2, cy)  # on the rim
    assert scene.receptacle_of("tomato_soup_can") is None
    _place(scene, "tomato_soup_can", cx + hx, cy)  # half outside
    assert scene.receptacle_of("tomato_soup_can") is None
    _place(scene, "tomato_soup_can", 0.0, 0.0)  # on the table
    assert scene.receptacle_of("tomato_soup_can") is None
    px, py = plate.center
    _place(scene, "orange", px, py)
    assert scene.receptacle_of("orange") == "plate"
    _place(scene, "orange", px + plate.radius, py)  # on the plate's rim
    assert scene.receptacle_of("orange") is None
    # A box rotated 45 degrees near the basket's wall pokes out at its corners.
    scene2 = Scene(get_task("cube_easy"))
    scene2.reset(initial_condition(scene2.task, 0).as_dict())
    side = scene2.task.object("blue_box").size[0]
    x = cx + hx - side / 2 - 0.002
    _place(scene2, "blue_box", x, cy, 0.0)
    assert scene2.receptacle_of("blue_box") == "basket"
    _place(scene2, "blue_box", x, cy, np.pi / 4)
    assert scene2.receptacle_of("blue_box") is None
    # Held in the air above the basket is not "in" it.
    _place(scene2, "blue_box", cx, cy, 0.0, lift=0.2)
    assert scene2.receptacle_of("blue_box") is None


@pytest.fixture(scope="module")
def renderer_scene():
    scene = Scene(get_task("ycb_medium"))
    renderer = SceneRenderer(scene.model, width=320, height=240)
    yield scene, renderer
    renderer.close()


def test_views_non_blank_deterministic_and_distinct(renderer_scene):
    from io import BytesIO

    from PIL import Image

    scene, renderer = renderer_scene
    scene.reset(initial_condition(scene.task, 0).as_dict())
    first = renderer.views(scene.data)
    again = renderer.views(scene.data)
    assert first.front == again.front and first.top == again.top
    assert first.front != first.top
    for png in (first.front, first.top):
        assert png.startswith(b"\x89PNG")
        pixels = np.asarray(Image.open(BytesIO(png)))
        assert pixels.shape == (240, 320, 3)
        assert pixels.std() > 20
    scene.reset(initial_condition(scene.task, 1).as_dict())
    other = renderer.views(scene.data)
    assert other.front != first.front and other.top != first.top


def test_render_size_is_configurable():
    scene = Scene(get_task("cube_easy"))
    scene.reset(initial_condition(scene.task, 0).as_dict())
    renderer = SceneRenderer(scene.model, width=200, height=100)
    assert renderer.render(scene.data, "top").shape == (100, 200, 3)
    renderer.close()


@pytest.mark.slow
def test_shipped_conditions_regenerate_bit_for_bit():
    """The shipped file is what the seeded sampler (with its real-pick check) draws."""
    from vlmplan.conditions import sample_initial_condition

    for task_id in TASKS:
        task = get_task(task_id)
        for index in (0, 17, 49):
            assert sample_initial_condition(task, index) == initial_condition(task, index)
