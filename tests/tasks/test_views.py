"""What the views show of each object: its pixels (found by segmentation rendering) have its
colour, and a YCB object its texture, in both views; the looks leave the physics alone."""

from __future__ import annotations

import colorsys
import copy

import mujoco
import numpy as np
import pytest

from vlmplan.render import SceneRenderer
from vlmplan.tasks import LOOK_VERSION, get_task, task_ids
from vlmplan.tasks.looks import has_look, look_of
from vlmplan.tasks.sampling import initial_condition
from vlmplan.tasks.scene import Scene, compiled_model

VIEWS = ("front", "top")
# The chromaticity's spread (detail()) below which an object looks flat-coloured: the flat
# primitives scored at most 1.5 in these views (the glint on a lid, the cube's faces), the least
# patterned look (the banana) 2.2.
PLAIN = 1.8
TRIALS = (0, 3)
# Hue families in degrees, from each family's lower bound (red wraps around 0).
FAMILIES = ((0, "red"), (15, "orange"), (45, "yellow"), (70, "green"), (165, "cyan"), (200, "blue"))
MANY_COLOURED = {"rubiks_cube"}  # green on top (its spec's colour), five colours round its sides


def hue_family(hue: float) -> str:
    degrees = 360.0 * hue
    if degrees >= 330.0:
        return "red"
    return [name for start, name in FAMILIES if degrees >= start][-1]


def colour_name(rgb: np.ndarray) -> str:
    """What a colour reads as: black, grey or white by value when unsaturated, else its hue's
    family, an orange dark enough being brown."""
    h, s, v = colorsys.rgb_to_hsv(*(float(c) for c in rgb))
    if v < 0.22:
        return "black"
    if s < 0.25:
        return "white" if v > 0.8 else "grey"
    family = hue_family(h)
    return "brown" if family == "orange" and v < 0.6 else family


def hsv(pixels: np.ndarray) -> np.ndarray:
    """(n, 3) RGB in [0, 1] -> (n, 3) HSV."""
    return np.array([colorsys.rgb_to_hsv(*p) for p in pixels]) if len(pixels) else pixels


def detail(image: np.ndarray, mask: np.ndarray) -> float:
    """How much the colour's chromaticity (RGB over its sum, in percent) varies over the
    object: its standard deviation, the largest of the three, over the pixels whose 3 x 3
    neighbourhood is all in ``mask`` (no edge pixels). White light's shading scales a colour,
    which leaves its chromaticity alone: a flat-coloured solid scores near 0 however it is
    lit, a skin or a print of several colours (a label, seams, seeds, stickers) does not."""
    rgb = image.astype(float)
    chroma = 100.0 * rgb / np.maximum(rgb.sum(axis=-1, keepdims=True), 60.0)
    h, w = mask.shape
    inner = mask[1:-1, 1:-1].copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            inner &= mask[1 + dy : h - 1 + dy, 1 + dx : w - 1 + dx]
    if inner.sum() < 2:
        return 0.0
    return float(chroma[1:-1, 1:-1][inner].std(axis=0).max())


@pytest.fixture(scope="module", params=task_ids())
def shown(request):
    """For one task, per trial and view: each object's pixels (n, 3) in [0, 1], its mask and
    the image."""
    task = get_task(request.param)
    scene = Scene(task)
    renderer = SceneRenderer(copy.deepcopy(scene.model))
    geom_object = {
        g: o.name
        for o in task.objects
        for g in range(scene.model.ngeom)
        if scene.model.geom_bodyid[g] == scene.obj_body[o.name]
    }
    out = {}
    for trial in TRIALS:
        scene.reset(initial_condition(task, trial).as_dict())
        for view in VIEWS:
            image = renderer.render(scene.data, view)
            ids = renderer.segment(scene.data, view)
            for name in task.object_names:
                mask = np.isin(ids, [g for g, o in geom_object.items() if o == name])
                out[trial, view, name] = (image[mask] / 255.0, mask, image)
    renderer.close()
    return task, out


def test_each_box_reads_as_its_name_in_both_views(shown):
    task, out = shown
    if task.id != "cube_easy":
        pytest.skip("Cube-Easy's boxes are named by their colour")
    wrong = []
    for (trial, view, name), (pixels, _, _) in out.items():
        assert len(pixels) > 150, f"{name} hardly visible in the {view} view of trial {trial}"
        seen = colour_name(pixels.mean(axis=0))
        if seen != name.removesuffix("_box"):
            wrong.append(f"trial {trial} {view}: {name} reads {seen} {np.round(pixels.mean(0), 2)}")
    assert not wrong, "\n".join(wrong)


def test_each_ycb_object_shows_its_texture_and_its_colour(shown):
    task, out = shown
    if task.id == "cube_easy":
        pytest.skip("Cube-Easy's boxes are plain")
    wrong = []
    for (trial, view, name), (pixels, mask, image) in out.items():
        spec = task.object(name)
        where = f"trial {trial} {view}: {name}"
        if len(pixels) < 150:
            wrong.append(f"{where} hardly visible ({len(pixels)} pixels)")
            continue
        if detail(image, mask) < PLAIN:
            wrong.append(f"{where} looks plain (detail {detail(image, mask):.1f})")
        colours = hsv(pixels)
        coloured = colours[(colours[:, 1] >= 0.3) & (colours[:, 2] >= 0.15)]
        families, counts = np.unique([hue_family(h) for h in coloured[:, 0]], return_counts=True)
        nominal = colour_name(np.asarray(spec.rgba[:3]))
        if name in MANY_COLOURED and view == "front":
            if (counts >= 0.05 * len(pixels)).sum() < 2:
                wrong.append(
                    f"{where} shows fewer than two colours: {dict(zip(families, counts, strict=True))}"
                )
        elif nominal in ("grey", "white"):
            if np.median(colours[:, 1]) >= 0.25:
                wrong.append(f"{where} is coloured, not {nominal}")
        elif len(coloured) < 0.1 * len(pixels):
            wrong.append(f"{where} is hardly coloured ({len(coloured)} of {len(pixels)})")
        else:
            dominant = families[counts.argmax()]
            expected = "orange" if nominal == "brown" else nominal
            if dominant != expected:
                wrong.append(f"{where} is mostly {dominant}, not {expected}")
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("task_id", task_ids())
def test_looks_change_no_mass_inertia_or_contact(task_id):
    """The visual geoms are meshes in group 1 without contact bits and weigh nothing; every
    body's mass and inertia are those of its collision geoms alone."""
    task = get_task(task_id)
    model = compiled_model(task)
    for spec in task.objects:
        vis = model.geom(f"{spec.name}_body_vis")
        assert vis.group[0] == 1 and vis.contype[0] == 0 and vis.conaffinity[0] == 0
        assert (vis.type[0] == mujoco.mjtGeom.mjGEOM_MESH) == has_look(spec)
        body = model.body(f"{spec.name}_root")
        solid = model.geom(f"{spec.name}_body")
        # The mass of the collision solid alone (its density times its volume).
        expected = spec.density * _volume(spec.shape, solid.size)
        assert body.mass[0] == pytest.approx(expected, rel=1e-9)
    assert LOOK_VERSION


@pytest.mark.parametrize("task_id", task_ids())
def test_the_physics_is_bit_identical_with_and_without_the_looks(task_id, monkeypatch):
    """The task compiled with every object left its flat primitive (``dress`` a no-op) has the
    same bodies, inertias, initial state and collision geoms, bit for bit: the looks change
    only what is drawn."""
    import vlmplan.tasks.mjcf as mjcf
    from vlmplan.tasks.scene import assemble_xml

    task = get_task(task_id)
    dressed = compiled_model(task)
    monkeypatch.setattr(mjcf, "dress", lambda model, spec: None)
    plain = mujoco.MjModel.from_xml_string(assemble_xml(task))
    for field in ("body_mass", "body_inertia", "body_ipos", "body_iquat", "qpos0", "body_pos"):
        assert np.array_equal(getattr(dressed, field), getattr(plain, field)), field
    assert dressed.ngeom == plain.ngeom
    solid = (plain.geom_contype != 0) | (plain.geom_conaffinity != 0)
    assert np.array_equal(solid, (dressed.geom_contype != 0) | (dressed.geom_conaffinity != 0))
    for field in (
        "geom_type",
        "geom_size",
        "geom_pos",
        "geom_quat",
        "geom_friction",
        "geom_solref",
        "geom_solimp",
        "geom_margin",
        "geom_gap",
        "geom_bodyid",
    ):
        assert np.array_equal(getattr(dressed, field)[solid], getattr(plain, field)[solid]), field
    looks = [spec for spec in task.objects if has_look(spec)]
    visual = [dressed.geom(f"{spec.name}_body_vis").id for spec in looks]
    assert all(dressed.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH for g in visual)
    assert all(plain.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH for g in visual)


def _volume(shape: str, size: np.ndarray) -> float:
    if shape == "box":
        return float(8 * np.prod(size))
    if shape == "cylinder":
        return float(np.pi * size[0] ** 2 * 2 * size[1])
    if shape == "sphere":
        return float(4 / 3 * np.pi * size[0] ** 3)
    if shape == "ellipsoid":
        return float(4 / 3 * np.pi * np.prod(size))
    r, half = size[0], size[1]  # capsule
    return float(np.pi * r**2 * 2 * half + 4 / 3 * np.pi * r**3)


def test_each_look_is_a_closed_mesh_of_the_objects_size():
    """Every look's mesh is closed with its faces outwards (a positive volume) and stays
    within a few millimetres of its object's box of extents."""
    for task_id in task_ids():
        for spec in get_task(task_id).objects:
            if not has_look(spec):
                continue
            look = look_of(spec)
            assert look.mesh.signed_volume() > 0, spec.name
            low, high = look.mesh.extents()
            half = 0.5 * np.asarray(spec.size)
            assert np.all(high <= half + 0.004) and np.all(low >= -half - 0.004), spec.name
            assert look.texture.dtype == np.uint8 and max(look.texture.shape[:2]) <= 512


def test_textures_are_written_once_by_content_and_where_the_cache_is_writable(
    tmp_path, monkeypatch
):
    from vlmplan.tasks.common import YCB
    from vlmplan.tasks.looks import asset_home, texture_file

    texels = look_of(YCB["apple"]).texture
    monkeypatch.setenv("VLMPLAN_CACHE_HOME", str(tmp_path / "cache"))
    path = texture_file("apple_look", texels)
    assert path.parent == asset_home() == tmp_path / "cache" / "looks" / LOOK_VERSION
    assert texture_file("apple_look", texels) == path and len(list(path.parent.iterdir())) == 1
    (tmp_path / "file").write_text("not a directory")
    monkeypatch.setenv("VLMPLAN_CACHE_HOME", str(tmp_path / "file"))  # cannot hold a folder
    elsewhere = texture_file("apple_look", texels)
    assert elsewhere.name == path.name and elsewhere.read_bytes() == path.read_bytes()
