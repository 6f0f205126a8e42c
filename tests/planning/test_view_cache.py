"""The views sent to a model: the PNG encoding keeps every pixel, and the view cache gives back
byte for byte what drawing the same state gives, and nothing for a state that differs."""

from __future__ import annotations

import io

import mujoco
import numpy as np
import pytest
from PIL import Image

from tests.planning.test_loop import Scripted, oracle_answer, spec
from vlmplan.models import build_model
from vlmplan.models.configs import OracleConfig
from vlmplan.planning.loop import TrialRunner, TrialSettings
from vlmplan.planning.view_cache import ViewCache
from vlmplan.render import SceneRenderer, encode_png, shared_renderer
from vlmplan.tasks import get_task
from vlmplan.tasks.sampling import initial_condition
from vlmplan.tasks.scene import Scene

TASK = get_task("cube_easy")
SMALL = TrialSettings(width=160, height=120)


def _pixels(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


@pytest.mark.parametrize("photo", [True, False])
@pytest.mark.parametrize("shape", [(480, 640, 3), (1, 1, 3), (7, 5, 3), (3, 2, 4)])
def test_png_keeps_every_pixel(shape, photo):
    pixels = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
    png = encode_png(pixels, photo)
    Image.open(io.BytesIO(png)).verify()  # a well-formed PNG (chunks and their CRCs)
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(png))), pixels)
    assert encode_png(pixels, photo) == png  # the same frame, the same bytes (answers key on them)


def test_a_rendered_view_survives_encoding_exactly():
    scene = Scene(TASK)
    scene.reset(initial_condition(TASK, 0).as_dict())
    renderer = SceneRenderer(scene.model, 160, 120)
    frame = renderer.render(scene.data, "top")
    renderer.close()
    assert np.array_equal(_pixels(encode_png(frame)), frame)


@pytest.fixture
def scene():
    scene = Scene(TASK)
    scene.reset(initial_condition(TASK, 0).as_dict())
    return scene


def test_a_state_drawn_before_comes_back_byte_for_byte(tmp_path, scene):
    renderer = shared_renderer(TASK, 160, 120)
    cache = ViewCache(tmp_path, 100)
    first = cache.views(renderer, scene.data)
    again = cache.views(renderer, scene.data)
    assert (cache.hits, cache.misses) == (1, 1)
    fresh = renderer.views(scene.data)
    assert (again.front, again.top) == (first.front, first.top) == (fresh.front, fresh.top)
    assert np.array_equal(again.front_pixels, fresh.front_pixels)
    assert np.array_equal(again.top_pixels, fresh.top_pixels)
    # Another process's cache on the same folder finds it too.
    other = ViewCache(tmp_path, 100)
    assert other.views(renderer, scene.data).front == first.front and other.hits == 1
    cache.close()
    other.close()


def test_a_state_that_differs_is_drawn(tmp_path, scene):
    renderer = shared_renderer(TASK, 160, 120)
    cache = ViewCache(tmp_path, 100)
    before = cache.views(renderer, scene.data)
    name = TASK.object_names[0]
    scene.data.joint(f"{name}_joint0").qpos[0] += 0.02  # one object moved by 2 cm
    mujoco.mj_forward(scene.model, scene.data)
    after = cache.views(renderer, scene.data)
    assert cache.misses == 2 and after.front != before.front
    assert after.front == renderer.views(scene.data).front
    # Another size is another renderer: its own key, whatever the state.
    bigger = cache.views(shared_renderer(TASK, 200, 150), scene.data)
    assert cache.misses == 3 and _pixels(bigger.front).shape == (150, 200, 3)
    cache.close()


def test_the_store_stays_within_its_cap(tmp_path, scene, monkeypatch):
    monkeypatch.setattr("vlmplan.planning.view_cache.PRUNE_EVERY", 1)
    renderer = shared_renderer(TASK, 160, 120)
    size = sum(map(len, renderer.views(scene.data).as_dict().values()))
    cache = ViewCache(tmp_path, 3.5 * size / 1e6)  # room for three states
    joint = scene.data.joint(f"{TASK.object_names[0]}_joint0")
    for _ in range(6):
        cache.views(renderer, scene.data)
        joint.qpos[0] += 0.01
        mujoco.mj_forward(scene.model, scene.data)
    stored = cache.table.run(lambda db: db.execute("SELECT SUM(bytes) FROM views").fetchone()[0])
    assert stored <= 3.5 * size
    joint.qpos[0] -= 0.01  # the last state drawn is among the kept ones
    mujoco.mj_forward(scene.model, scene.data)
    cache.views(renderer, scene.data)
    assert cache.hits == 1
    cache.close()


def test_trials_with_the_cache_send_and_keep_the_same_images(tmp_path):
    """Six planners start from each initial condition: the second trial of a state draws
    nothing, and what every trial sends and keeps is what drawing each view gives."""
    oracle = build_model(OracleConfig(id="oracle"), None)

    def run(view_cache):
        model = Scripted(oracle_answer(oracle), takes_images=True)
        runner = TrialRunner(TASK, model, spec(horizon=14), SMALL, view_cache=view_cache)
        record, images = runner.run(0)
        sent = [m.messages[0]["content"][1]["image_url"]["url"] for m in model.queries]
        return record, images, sent

    _, plain, plain_sent = run(None)
    cache = ViewCache(tmp_path, 100)
    _, first, first_sent = run(cache)
    misses = cache.misses
    _, again, again_sent = run(cache)
    assert cache.misses == misses and cache.hits == misses  # the second trial drew nothing
    views = [n for n in plain if n.startswith("q")]
    assert views and all(plain[n] == first[n] == again[n] for n in views)
    assert plain_sent == first_sent == again_sent
    cache.close()
