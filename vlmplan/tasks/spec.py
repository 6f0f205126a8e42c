"""What a task *is*, as data: its objects, receptacles, rules and prompt text."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from vlmplan.tasks.rules import Rule

# Shapes: sizes are full extents in metres along the object's own axes. Ellipsoids and capsules
# lie on their side with their long axis along the object's x (a prolate fruit standing on its
# tip would fall over the moment physics runs).
SHAPES = ("box", "cylinder", "sphere", "ellipsoid", "capsule")


@dataclass(frozen=True)
class ObjectSpec:
    """One graspable object: ``size`` is (x, y, z) full extents in metres."""

    name: str
    shape: str
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    density: float = 500.0

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"object {self.name!r}: shape {self.shape!r} not in {SHAPES}")

    @property
    def height(self) -> float:
        return self.size[2]

    @property
    def width(self) -> float:
        """The smaller horizontal extent: what the fingers close across."""
        return min(self.size[0], self.size[1])

    @property
    def footprint_radius(self) -> float:
        """Radius of the smallest upright circle around the footprint, at any yaw."""
        return (
            0.5 * float(np.hypot(self.size[0], self.size[1]))
            if self.shape == "box"
            else 0.5 * max(self.size[0], self.size[1])
        )

    def hull_points(self, n: int = 24) -> np.ndarray:
        """Points in the object's frame whose convex hull contains the object (conservative).
        Computed once per object and size; the array is read-only."""
        return _hull_points(self, n)

    def _make_hull_points(self, n: int) -> np.ndarray:
        sx, sy, sz = (0.5 * s for s in self.size)
        if self.shape == "box":
            corners = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
            return corners
        # Round shapes: a circumscribed polygon (vertex radius r / cos(pi / n)) on a few levels.
        inflate = 1.0 / np.cos(np.pi / n)
        angles = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        ring = np.stack([np.cos(angles), np.sin(angles)], axis=1) * inflate
        if self.shape == "cylinder":
            levels = [(-sz, 1.0), (sz, 1.0)]
            pts = [
                np.column_stack([ring[:, 0] * sx, ring[:, 1] * sy, np.full(n, z)])
                for z, _ in levels
            ]
            return np.concatenate(pts)
        if self.shape == "capsule":
            r, half_len = sy, sx - sy
            pts = []
            for cx in (-half_len, half_len):
                for zf in np.linspace(-1.0, 1.0, 5):
                    rr = r * np.sqrt(max(0.0, 1 - zf * zf)) * inflate / np.cos(np.pi / 10)
                    pts.append(
                        np.column_stack([cx + ring[:, 0] * rr, ring[:, 1] * rr, np.full(n, zf * r)])
                    )
            return np.concatenate(pts)
        # sphere / ellipsoid: latitude rings, each circumscribed, plus the poles.
        pts = [np.array([[0.0, 0.0, -sz], [0.0, 0.0, sz]])]
        lat_n = 8
        lat_inflate = 1.0 / np.cos(np.pi / (2 * lat_n))
        for lat in np.linspace(-np.pi / 2, np.pi / 2, lat_n + 1)[1:-1]:
            c = np.cos(lat) * lat_inflate
            pts.append(
                np.column_stack(
                    [ring[:, 0] * sx * c, ring[:, 1] * sy * c, np.full(n, np.sin(lat) * sz)]
                )
            )
        pts.append(
            np.column_stack(
                [ring[:, 0] * sx * lat_inflate, ring[:, 1] * sy * lat_inflate, np.zeros(n)]
            )
        )
        return np.concatenate(pts)


@functools.cache
def _hull_points(spec: ObjectSpec, n: int) -> np.ndarray:
    pts = spec._make_hull_points(n)
    pts.setflags(write=False)
    return pts


@dataclass(frozen=True)
class Receptacle:
    """A basket (rectangular, ``half_size`` inner half extents) or a plate (``radius`` inner)."""

    name: str
    kind: str  # "basket" | "plate"
    center: tuple[float, float]
    half_size: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.0
    rim_height: float = 0.015
    wall: float = 0.01
    floor: float = 0.005

    def contains_xy(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Which of the points ``xy`` (…, 2) lie within the inner boundary shrunk by ``margin``."""
        d = np.asarray(xy, dtype=float) - np.asarray(self.center)
        if self.kind == "basket":
            return (np.abs(d[..., 0]) <= self.half_size[0] - margin) & (
                np.abs(d[..., 1]) <= self.half_size[1] - margin
            )
        return np.hypot(d[..., 0], d[..., 1]) <= self.radius - margin

    def describe(self) -> str:
        cx, cy = self.center
        if self.kind == "basket":
            hx, hy = self.half_size
            return f"- {self.name}: x from {cx - hx:.3f} to {cx + hx:.3f}, y from {cy - hy:.3f} to {cy + hy:.3f}"
        return f"- {self.name}: centre ({cx:.3f}, {cy:.3f}), radius {self.radius:.3f}"


@dataclass(frozen=True)
class TaskSpec:
    """A task environment: what the scene holds, where objects start, and the rules."""

    id: str
    title: str
    objects: tuple[ObjectSpec, ...]
    receptacles: tuple[Receptacle, ...]
    rules: tuple[Rule, ...]
    place_range: tuple[float, float] = (-0.5, 0.5)  # allowed x and y of a place, as the prompt says

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.objects)

    @property
    def k(self) -> int:
        """Task length: one pick and one place per object."""
        return 2 * len(self.objects)

    def object(self, name: str) -> ObjectSpec:
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise KeyError(f"unknown object {name!r}; the objects are: {', '.join(self.object_names)}")

    def receptacle(self, name: str) -> Receptacle:
        for rec in self.receptacles:
            if rec.name == name:
                return rec
        raise KeyError(
            f"unknown receptacle {name!r}; known: {', '.join(r.name for r in self.receptacles)}"
        )

    def prompt_path(self) -> str:
        from importlib.resources import files

        return str(files("vlmplan") / "prompts" / f"env_{self.id}.txt")

    def description(self) -> str:
        with open(self.prompt_path(), encoding="utf-8") as f:
            return f.read()
