"""Shapes and receptacles carry their own behaviour: extents, containment, clearance, their
prompt line and their MJCF; every shape's hull bounds the solid it builds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from vlmplan.motion.gripper import grasp_yaw_candidates
from vlmplan.tasks import get_task, task_ids
from vlmplan.tasks.spec import SHAPES, Basket, ObjectSpec, Plate

OBJECTS = {o.name: o for t in task_ids() for o in get_task(t).objects}
RECEPTACLES = {r.name: r for t in task_ids() for r in get_task(t).receptacles}


def _surface(spec: ObjectSpec, n: int = 4000) -> np.ndarray:
    """Points on the solid the MuJoCo geom describes, in the object's frame."""
    rng = np.random.default_rng(0)
    kind, size, quat = spec.geometry.geom(spec.size)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    if kind in ("sphere", "ellipsoid"):
        return u * (np.array(size) if kind == "ellipsoid" else size[0])
    if kind == "box":
        return rng.uniform(-1, 1, size=(n, 3)) * np.array(size)
    if kind == "cylinder":
        r, h = size
        ang = rng.uniform(0, 2 * np.pi, n)
        return np.column_stack([r * np.cos(ang), r * np.sin(ang), rng.uniform(-h, h, n)])
    r, half = size  # capsule along its own z, turned to lie along x
    axis = rng.uniform(-half, half, n)
    pts = np.column_stack([r * u[:, 0], r * u[:, 1], axis + np.sign(u[:, 2]) * r * np.abs(u[:, 2])])
    assert quat == (0.7071067811865476, 0.0, 0.7071067811865476, 0.0)
    return pts[:, [2, 1, 0]] * np.array([1, 1, -1])


def _outside_m(spec: ObjectSpec) -> float:
    """How far the solid reaches outside the hull of ``hull_points`` (m; <= 0: inside)."""
    hull = ConvexHull(spec.hull_points())
    pts = _surface(spec)
    return float((pts @ hull.equations[:, :3].T + hull.equations[:, 3]).max())


@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_every_hull_bounds_the_solid_its_geom_builds(name):
    """Round solids included: their outline rings alone fell short near the poles by up to
    0.9 mm (spheres, ellipsoids) and 2.2 mm (the banana's capsule)."""
    assert _outside_m(OBJECTS[name]) <= 1e-9


@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_the_hull_adds_nothing_to_the_outline_s_extents_or_footprint(name):
    spec = OBJECTS[name]
    hull, outline = spec.hull_points(), spec.geometry.outline_points(spec.size, 24)
    assert np.allclose(hull.max(0), outline.max(0)) and np.allclose(hull.min(0), outline.min(0))
    angles = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    directions = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    assert np.allclose(
        (hull[:, :2] @ directions.T).max(0), (spec.outline_xy() @ directions.T).max(0)
    )


def test_shapes_say_their_symmetry_and_the_gripper_closes_across_the_narrow_axis():
    assert {n for n, s in SHAPES.items() if s.round} == {"sphere", "cylinder"}
    box = ObjectSpec("b", "box", (0.04, 0.08, 0.05), (1, 0, 0, 1))
    wide = ObjectSpec("w", "box", (0.08, 0.04, 0.05), (1, 0, 0, 1))
    square = ObjectSpec("s", "box", (0.05, 0.05, 0.05), (1, 0, 0, 1))
    fruit = ObjectSpec("f", "ellipsoid", (0.09, 0.06, 0.06), (1, 0, 0, 1))
    can = ObjectSpec("c", "cylinder", (0.06, 0.06, 0.1), (1, 0, 0, 1))
    assert grasp_yaw_candidates(box, 0.2) == [0.2]
    assert grasp_yaw_candidates(wide, 0.2) == [0.2 + np.pi / 2]
    assert grasp_yaw_candidates(square, 0.2) == [0.2, 0.2 + np.pi / 2]
    assert grasp_yaw_candidates(fruit, 0.2) == [0.2 + np.pi / 2]
    assert grasp_yaw_candidates(can, 0.2) == [0.0, np.pi / 2]
    with pytest.raises(ValueError, match="shape 'cone' not in"):
        ObjectSpec("x", "cone", (0.1, 0.1, 0.1), (1, 0, 0, 1))


@pytest.mark.parametrize("name", sorted(RECEPTACLES))
def test_a_receptacle_knows_its_extent_contents_clearance_and_model(name):
    rec = RECEPTACLES[name]
    rng = np.random.default_rng(1)
    (cx, cy), (hx, hy) = rec.center, rec.half_extent
    xy = rng.uniform(-0.3, 0.3, size=(5000, 2)) + np.array(rec.center)
    inside = rec.contains_xy(xy)
    assert inside.any() and not inside.all()
    assert (np.abs(xy[inside] - rec.center) <= np.array([hx, hy]) + 1e-12).all()  # the extent
    assert (rec.contains_xy(xy, margin=0.01) <= inside).all()  # a margin only shrinks it
    for x, y in xy[inside][:50]:
        assert not rec.keeps_clear(x, y, 0.001)  # on it is not clear of it
    far = (cx + hx + rec.wall + 0.05, cy)
    assert rec.keeps_clear(*far, 0.049) and not rec.keeps_clear(*far, 0.051)
    assert rec.describe().startswith(f"- {rec.name}: ")
    model = rec.model()
    assert model.name == rec.name


def test_receptacle_lines_in_the_prompt():
    basket = Basket("basket", (0.1, -0.2), half_size=(0.1, 0.05))
    plate = Plate("plate", (0.0, 0.25), radius=0.09)
    assert basket.describe() == "- basket: x from 0.000 to 0.200, y from -0.250 to -0.150"
    assert plate.describe() == "- plate: centre (0.000, 0.250), radius 0.090"
    assert plate.half_extent == (0.09, 0.09) and basket.half_extent == (0.1, 0.05)
