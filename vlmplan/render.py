"""Off-screen rendering of the two camera views to PNG, with the GL backend chosen for the machine."""

from __future__ import annotations

import io
import os
import shutil
from dataclasses import dataclass, field

import numpy as np


def detect_gl_backend() -> str:
    """``egl`` where an NVIDIA GPU is visible, else ``osmesa`` (CPU)."""
    if os.path.exists("/dev/nvidia0") or shutil.which("nvidia-smi"):
        return "egl"
    return "osmesa"


def configure_gl() -> str:
    """Choose the backend before MuJoCo creates a context; ``MUJOCO_GL`` from the user wins."""
    backend = os.environ.get("MUJOCO_GL") or detect_gl_backend()
    os.environ["MUJOCO_GL"] = backend
    if backend in ("osmesa", "egl"):
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


@dataclass(frozen=True)
class Views:
    """The two PNG views sent with a query (and the front view's pixels, for the storyboard)."""

    front: bytes
    top: bytes
    front_pixels: np.ndarray | None = field(default=None, repr=False, compare=False)

    def as_dict(self) -> dict[str, bytes]:
        return {"front": self.front, "top": self.top}


def encode_png(pixels: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


class SceneRenderer:
    """One off-screen renderer per scene, reused for every query (creating one costs ~50 ms)."""

    def __init__(self, model, width: int = 640, height: int = 480) -> None:  # model: mujoco.MjModel
        configure_gl()
        import mujoco

        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            model.vis.global_.offwidth = max(width, model.vis.global_.offwidth)
            model.vis.global_.offheight = max(height, model.vis.global_.offheight)
        self.width, self.height = width, height
        # Software GL pays for every sample and every pass: no multisampling, shadows or
        # reflections, which the planner does not need to see the layout.
        model.vis.quality.offsamples = 0
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        scene = self._renderer.scene
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._option = mujoco.MjvOption()
        self._option.geomgroup[0] = 0  # collision geoms; the visual duplicates are in group 1
        self._option.sitegroup[:] = 0  # robosuite's grip-site markers

    def render(self, data, camera: str) -> np.ndarray:
        self._renderer.update_scene(data, camera=camera, scene_option=self._option)
        return self._renderer.render()

    def views(self, data) -> Views:
        front = self.render(data, "front")
        return Views(encode_png(front), encode_png(self.render(data, "top")), front)

    def close(self) -> None:
        self._renderer.close()
