"""Off-screen rendering of the two camera views to PNG, with the GL backend chosen for the machine."""

from __future__ import annotations

import atexit
import copy
import os
import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from vlmplan.concurrency import once
from vlmplan.gl import configure_gl, detect_gl_backend  # noqa: F401 (importable here too)
from vlmplan.png import PNG_FORMAT, encode_png  # noqa: F401 (importable here too)

if TYPE_CHECKING:
    import mujoco

    from vlmplan.tasks.spec import TaskSpec


@dataclass(frozen=True)
class Views:
    """The two PNG views sent with a query, and their pixels (for the storyboard and the
    trial page's thumbnails, which then decode no PNG)."""

    front: bytes
    top: bytes
    front_pixels: np.ndarray | None = field(default=None, repr=False, compare=False)
    top_pixels: np.ndarray | None = field(default=None, repr=False, compare=False)

    def as_dict(self) -> dict[str, bytes]:
        return {"front": self.front, "top": self.top}


@dataclass(frozen=True)
class Lighting:
    """The light the views are drawn in, set on the renderer's model: robosuite's arena has a
    directional light from above and MuJoCo a headlight at the camera, at full strength
    together. Facing both, as every upward face does from the top camera, they washed the
    colours out (the grey box white, the black one grey, the brown one tan), and the
    headlight's specular put a glare on every face square to the camera. Here the two add up
    to about 1 on an upward face seen from above, with no headlight glare. The light is part of
    the scene's look: change ``vlmplan.tasks.LOOK_VERSION`` with it."""

    ambient: float = 0.22  # the headlight's ambient: the shadowed faces' floor
    headlight: float = 0.32  # the headlight's diffuse
    sun: float = 0.42  # each of the model's lights' diffuse
    sun_specular: float = 0.12
    headlight_specular: float = 0.0

    def apply(self, model: mujoco.MjModel) -> None:
        head = model.vis.headlight
        head.ambient[:] = self.ambient
        head.diffuse[:] = self.headlight
        head.specular[:] = self.headlight_specular
        model.light_ambient[:] = 0.0
        model.light_diffuse[:] = self.sun
        model.light_specular[:] = self.sun_specular


LIGHTING = Lighting()


class SceneRenderer:
    """An off-screen renderer of a scene's model, used from the thread that made it (a GL
    context is current in one thread). Creating one costs about 0.45 s on software GL. It sets
    :data:`LIGHTING` on ``model`` (which only drawing reads)."""

    def __init__(self, model: mujoco.MjModel, width: int = 640, height: int = 480) -> None:
        configure_gl()
        import mujoco

        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            model.vis.global_.offwidth = max(width, model.vis.global_.offwidth)
            model.vis.global_.offheight = max(height, model.vis.global_.offheight)
        self.width, self.height = width, height
        # Software GL pays for every sample and every pass: no multisampling, shadows or
        # reflections, which the planner does not need to see the layout.
        model.vis.quality.offsamples = 0
        LIGHTING.apply(model)
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        scene = self._renderer.scene
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._option = mujoco.MjvOption()
        self._option.geomgroup[0] = 0  # collision geoms; the visual duplicates are in group 1
        self._option.sitegroup[:] = 0  # robosuite's grip-site markers

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        self._renderer.update_scene(data, camera=camera, scene_option=self._option)
        return self._renderer.render()

    def segment(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """Which geom each pixel of the view shows (height, width), -1 for none."""
        import mujoco

        self._renderer.enable_segmentation_rendering()
        try:
            self._renderer.update_scene(data, camera=camera, scene_option=self._option)
            ids = self._renderer.render()
        finally:
            self._renderer.disable_segmentation_rendering()
        return np.where(ids[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, ids[..., 0], -1)

    def views(self, data: mujoco.MjData) -> Views:
        front = self.render(data, "front")
        top = self.render(data, "top")
        return Views(encode_png(front), encode_png(top), front, top)

    def close(self) -> None:
        self._renderer.close()


@dataclass
class RenderStats:
    """What a :class:`SharedRenderer` did: views drawn, and seconds drawing them (on its thread)
    and waiting for its thread (in the callers')."""

    frames: int = 0
    draw_s: float = 0.0
    wait_s: float = 0.0


class SharedRenderer:
    """One task's renderer for every trial thread of the process.

    The drawing runs on one thread of its own, which owns the GL context: one context instead of
    one per trial thread (0.45 s each to create, and 16 of them at once made each view cost
    2 to 6 s), and software GL gains nothing from a second drawing thread (2 threads: 21 ms a
    view against 24 ms). The PNG encoding runs in the caller's thread, where it does run in
    parallel (Pillow releases the interpreter lock). The caller's ``data`` must not change
    until the call returns, which it cannot while its thread waits here. The pixels are those
    of a :class:`SceneRenderer` of the scene's own model (rendering reads nothing the collision
    checks change on a scene's model copy)."""

    def __init__(self, model: Any, width: int = 640, height: int = 480) -> None:
        self.width, self.height = width, height
        self.drawn_model = model  # as drawn: the renderer sets its lighting (the views' key)
        self.gl_name = _gl_backend()  # and the GL renderer's own name, once it is made
        self.stats = RenderStats()
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._stats_lock = threading.Lock()
        ready: Future = Future()
        self._thread = threading.Thread(
            target=self._serve, args=(model, ready), name="render", daemon=True
        )
        self._thread.start()
        ready.result()  # a GL failure raises here, in the caller

    def _serve(self, model: Any, ready: Future) -> None:
        try:
            renderer = SceneRenderer(model, self.width, self.height)
        except BaseException as err:
            ready.set_exception(err)
            return
        self.gl_name = _gl_renderer_name(self.gl_name)
        ready.set_result(None)
        while True:
            request = self._requests.get()
            if request is None:
                renderer.close()
                return
            data, cameras, future, asked = request
            if not future.set_running_or_notify_cancel():
                continue
            start = time.perf_counter()
            try:
                frames = [renderer.render(data, camera) for camera in cameras]
            except BaseException as err:
                future.set_exception(err)
                continue
            end = time.perf_counter()
            with self._stats_lock:
                self.stats.frames += len(cameras)
                self.stats.draw_s += end - start
                self.stats.wait_s += start - asked
            future.set_result(frames)

    def _draw(self, data: Any, cameras: tuple[str, ...]) -> list[np.ndarray]:
        future: Future = Future()
        self._requests.put((data, cameras, future, time.perf_counter()))
        return future.result()

    def render(self, data: Any, camera: str) -> np.ndarray:
        return self._draw(data, (camera,))[0]

    def views(self, data: Any) -> Views:
        front, top = self._draw(data, ("front", "top"))
        return Views(encode_png(front), encode_png(top), front, top)

    def close(self) -> None:
        if self._thread.is_alive():
            self._requests.put(None)
            self._thread.join(timeout=10)


_shared: list[SharedRenderer] = []


@once
def shared_renderer(task: TaskSpec, width: int = 640, height: int = 480) -> SharedRenderer:
    """The process's renderer of ``task`` at this size (made on first use, closed at exit)."""
    from vlmplan.tasks.scene import compiled_model

    renderer = SharedRenderer(copy.deepcopy(compiled_model(task)), width, height)
    _shared.append(renderer)
    return renderer


@atexit.register
def _close_shared() -> None:
    for renderer in _shared:
        renderer.close()


class RendererError(RuntimeError):
    """The off-screen renderer cannot start on this machine: the job stops before its first
    trial (exit 2), saying what to change, instead of every trial failing."""


def probe_renderer(task: TaskSpec, width: int, height: int) -> None:
    """Start the process's renderer of ``task`` at this size now (its trials then use it), so a
    machine without a working GL backend, or a size the GL cannot make, stops the job with the
    fix; else :class:`RendererError`."""
    try:
        shared_renderer(task, width, height)
    except Exception as err:
        raise RendererError(
            f"the renderer cannot start (MUJOCO_GL={_gl_backend()}, {width}x{height}: "
            f"{type(err).__name__}: {err}); for CPU rendering install OSMesa (sudo apt-get "
            "install libosmesa6, or make sysdeps) with MUJOCO_GL=osmesa or unset; on a GPU "
            "machine set MUJOCO_GL=egl; a smaller render.width/height if the size is refused; "
            "or run without views: model.images=false (and record.scene_views=false)"
        ) from err


def _gl_renderer_name(backend: str) -> str:
    """The current GL context's renderer and version (``llvmpipe (LLVM 15.0.6, 256 bits)``):
    two GL implementations may draw the same scene in different pixels."""
    try:
        from OpenGL import GL

        names = (GL.glGetString(GL.GL_RENDERER), GL.glGetString(GL.GL_VERSION))
        return f"{backend}: " + " / ".join(n.decode("utf-8", "replace") for n in names if n)
    except Exception:  # no PyOpenGL for this backend: its name alone
        return backend


def _gl_backend() -> str:
    """The GL backend MuJoCo chose when it was imported (robosuite may change ``MUJOCO_GL``
    after that, so the variable does not say)."""
    try:
        import mujoco.gl_context

        return str(mujoco.gl_context.GLContext.__module__).rsplit(".", 1)[-1]
    except (ImportError, AttributeError):
        return os.environ.get("MUJOCO_GL", "unset")
