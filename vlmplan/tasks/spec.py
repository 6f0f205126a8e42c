"""What a task *is*, as data: its objects, receptacles, rules and prompt text."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlmplan.tasks.rules import Rule

Size = tuple[float, float, float]
Quat = tuple[float, float, float, float]
_UPRIGHT: Quat = (1.0, 0.0, 0.0, 0.0)
_LIE_ALONG_X: Quat = (0.7071067811865476, 0.0, 0.7071067811865476, 0.0)  # z axis -> x axis


class Shape:
    """An object's primitive geometry. Sizes are full extents in metres along the object's own
    axes. Ellipsoids and capsules lie on their side with their long axis along the object's x
    (a prolate fruit standing on its tip would fall over the moment physics runs)."""

    name: str
    round: bool = False  # the footprint is a circle: every yaw looks the same from above

    def footprint_radius(self, size: Size) -> float:
        """Radius of the smallest upright circle around the footprint, at any yaw."""
        return 0.5 * max(size[0], size[1])

    def narrow_axis(self, size: Size) -> int | None:
        """The horizontal axis (0: x, 1: y) across which the object is narrower; None when
        neither is (a square or round footprint)."""
        return None if self.round else 1

    def hull_points(self, size: Size, n: int) -> np.ndarray:
        """Points in the object's frame whose convex hull bounds the object (checked against
        the solid in ``tests/tasks/test_spec.py``): :meth:`outline_points`, and for round
        solids the rings that bound them near their poles too."""
        return self.outline_points(size, n)

    def outline_points(self, size: Size, n: int) -> np.ndarray:
        """Points whose projection bounds the upright object's footprint (what placing and
        sampling test)."""
        raise NotImplementedError

    def geom(self, size: Size) -> tuple[str, tuple[float, ...], Quat]:
        """The MuJoCo geom: its type, its size parameters and its orientation in the body."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return self.name


def _tangent_rings(n: int, steps: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The unit sphere's bounding rings as (xy, z): in a meridian, the vertices of the polygon
    whose edges touch the circle at every ``pi / steps`` from pole to pole (each vertex midway,
    at radius 1 / cos(pi / (2 steps))), turned into :func:`_ring` polygons. Their hull bounds
    the sphere everywhere; the poles' edges are flat at z = ±1 and the widest ring reaches
    radius 1, so they add nothing to the extents or the footprint."""
    half = np.pi / (2 * steps)
    lats = np.linspace(-np.pi / 2 + half, np.pi / 2 - half, steps)
    radius = 1.0 / np.cos(half)
    ring = _ring(n)
    xy = np.concatenate([ring * (np.cos(lat) * radius) for lat in lats])
    z = np.repeat(np.sin(lats) * radius, n)
    return xy, z


def _ring(n: int) -> np.ndarray:
    """Unit directions of a polygon circumscribed about the unit circle (vertex radius
    1 / cos(pi / n)): rings of them bound round shapes from outside."""
    angles = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.stack([np.cos(angles), np.sin(angles)], axis=1) * (1.0 / np.cos(np.pi / n))


class Box(Shape):
    name = "box"

    def footprint_radius(self, size: Size) -> float:
        return 0.5 * float(np.hypot(size[0], size[1]))

    def narrow_axis(self, size: Size) -> int | None:
        if abs(size[0] - size[1]) < 1e-6:
            return None
        return 0 if size[0] < size[1] else 1

    def outline_points(self, size: Size, n: int) -> np.ndarray:
        sx, sy, sz = (0.5 * s for s in size)
        return np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])

    def geom(self, size: Size) -> tuple[str, tuple[float, ...], Quat]:
        return "box", tuple(0.5 * s for s in size), _UPRIGHT


class Cylinder(Shape):
    name = "cylinder"
    round = True

    def outline_points(self, size: Size, n: int) -> np.ndarray:
        sx, sy, sz = (0.5 * s for s in size)
        ring = _ring(n)
        return np.concatenate(
            [np.column_stack([ring[:, 0] * sx, ring[:, 1] * sy, np.full(n, z)]) for z in (-sz, sz)]
        )

    def geom(self, size: Size) -> tuple[str, tuple[float, ...], Quat]:
        return "cylinder", (0.5 * size[0], 0.5 * size[2]), _UPRIGHT


class Capsule(Shape):
    """Lying along x: a cylinder of the y radius with hemispherical ends."""

    name = "capsule"

    def outline_points(self, size: Size, n: int) -> np.ndarray:
        sx, sy, _ = (0.5 * s for s in size)
        ring, inflate = _ring(n), 1.0 / np.cos(np.pi / n)
        r, half_len = sy, sx - sy
        pts = []
        for cx in (-half_len, half_len):
            for zf in np.linspace(-1.0, 1.0, 5):
                rr = r * np.sqrt(max(0.0, 1 - zf * zf)) * inflate / np.cos(np.pi / 10)
                pts.append(
                    np.column_stack([cx + ring[:, 0] * rr, ring[:, 1] * rr, np.full(n, zf * r)])
                )
        return np.concatenate(pts)

    def hull_points(self, size: Size, n: int) -> np.ndarray:
        """The outline's rings are inflated sideways only: near its poles each end sphere
        passed them by up to 2.2 mm (the banana); the tangent rings bound it everywhere."""
        r, half_len = 0.5 * size[1], 0.5 * size[0] - 0.5 * size[1]
        xy, z = _tangent_rings(n)
        caps = [
            np.column_stack([cx + xy[:, 0] * r, xy[:, 1] * r, z * r])
            for cx in (-half_len, half_len)
        ]
        return np.concatenate([self.outline_points(size, n), *caps])

    def geom(self, size: Size) -> tuple[str, tuple[float, ...], Quat]:
        sx, sy = 0.5 * size[0], 0.5 * size[1]
        return "capsule", (sy, sx - sy), _LIE_ALONG_X  # radius, half length of the cylinder


class Ellipsoid(Shape):
    name = "ellipsoid"

    def outline_points(self, size: Size, n: int) -> np.ndarray:
        """Latitude rings, each circumscribed sideways, plus the poles."""
        sx, sy, sz = (0.5 * s for s in size)
        ring = _ring(n)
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

    def hull_points(self, size: Size, n: int) -> np.ndarray:
        """The outline's rings are inflated sideways only: between them, most near the poles,
        the solid passed them by up to 2 % of its radius; the tangent rings bound it
        everywhere."""
        sx, sy, sz = (0.5 * s for s in size)
        xy, z = _tangent_rings(n)
        caps = np.column_stack([xy[:, 0] * sx, xy[:, 1] * sy, z * sz])
        return np.concatenate([self.outline_points(size, n), caps])

    def geom(self, size: Size) -> tuple[str, tuple[float, ...], Quat]:
        return "ellipsoid", tuple(0.5 * s for s in size), _UPRIGHT


class Sphere(Ellipsoid):
    name = "sphere"
    round = True

    def geom(self, size: Size) -> tuple[str, tuple[float, ...], Quat]:
        return "sphere", (0.5 * size[0],), _UPRIGHT


SHAPES: dict[str, Shape] = {
    s.name: s for s in (Box(), Cylinder(), Sphere(), Ellipsoid(), Capsule())
}


@dataclass(frozen=True)
class ObjectSpec:
    """One graspable object: ``shape`` names one of :data:`SHAPES`; ``size`` is (x, y, z) full
    extents in metres."""

    name: str
    shape: str
    size: Size
    rgba: tuple[float, float, float, float]
    density: float = 500.0

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"object {self.name!r}: shape {self.shape!r} not in {tuple(SHAPES)}")

    @property
    def geometry(self) -> Shape:
        return SHAPES[self.shape]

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
        return self.geometry.footprint_radius(self.size)

    def hull_points(self, n: int = 24) -> np.ndarray:
        """Points in the object's frame whose convex hull bounds the object
        (:meth:`Shape.hull_points`). Computed once per object and size; read-only."""
        return _hull_points(self, n)

    def outline_xy(self, n: int = 24) -> np.ndarray:
        """Points in the object's frame, (x, y), whose hull is the upright object's footprint
        (:meth:`Shape.outline_points`). Computed once; read-only."""
        return _outline_xy(self, n)


@functools.cache
def _hull_points(spec: ObjectSpec, n: int) -> np.ndarray:
    pts = spec.geometry.hull_points(spec.size, n)
    pts.setflags(write=False)
    return pts


@functools.cache
def _outline_xy(spec: ObjectSpec, n: int) -> np.ndarray:
    pts = spec.geometry.outline_points(spec.size, n)[:, :2].copy()
    pts.setflags(write=False)
    return pts


@dataclass(frozen=True)
class Receptacle:
    """Where objects go: ``center`` of the inner floor, a rim of ``rim_height`` and ``wall``
    thickness around the inner boundary, a floor ``floor`` thick."""

    name: str
    center: tuple[float, float]
    rim_height: float = 0.015
    wall: float = 0.01
    floor: float = 0.005

    @property
    def half_extent(self) -> tuple[float, float]:
        """Half extents in x and y of the box around the inner boundary."""
        raise NotImplementedError

    def contains_xy(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Which of the points ``xy`` (…, 2) lie within the inner boundary shrunk by ``margin``."""
        raise NotImplementedError

    def keeps_clear(self, x: float, y: float, radius: float) -> bool:
        """Whether a circle of ``radius`` at (x, y) stays off the receptacle, walls included."""
        raise NotImplementedError

    def describe(self) -> str:
        """The receptacle's line in the prompt's scene description."""
        raise NotImplementedError

    def model(self) -> Any:
        """Its MJCF, as a robosuite object (``tasks.mjcf``)."""
        raise NotImplementedError


@dataclass(frozen=True)
class Basket(Receptacle):
    """A rectangular tray: ``half_size`` is the inner half extents."""

    half_size: tuple[float, float] = (0.0, 0.0)

    @property
    def half_extent(self) -> tuple[float, float]:
        return self.half_size

    def contains_xy(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        d = np.asarray(xy, dtype=float) - np.asarray(self.center)
        return (np.abs(d[..., 0]) <= self.half_size[0] - margin) & (
            np.abs(d[..., 1]) <= self.half_size[1] - margin
        )

    def keeps_clear(self, x: float, y: float, radius: float) -> bool:
        cx, cy = self.center
        hx, hy = self.half_size[0] + self.wall, self.half_size[1] + self.wall
        dx, dy = max(abs(x - cx) - hx, 0.0), max(abs(y - cy) - hy, 0.0)
        return not np.hypot(dx, dy) < radius

    def describe(self) -> str:
        (cx, cy), (hx, hy) = self.center, self.half_size
        return f"- {self.name}: x from {cx - hx:.3f} to {cx + hx:.3f}, y from {cy - hy:.3f} to {cy + hy:.3f}"

    def model(self) -> Any:
        from vlmplan.tasks.mjcf import basket_model

        return basket_model(self)


@dataclass(frozen=True)
class Plate(Receptacle):
    """A disc with a low rim: ``radius`` is the inner radius."""

    radius: float = 0.0

    @property
    def half_extent(self) -> tuple[float, float]:
        return (self.radius, self.radius)

    def contains_xy(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        d = np.asarray(xy, dtype=float) - np.asarray(self.center)
        return np.hypot(d[..., 0], d[..., 1]) <= self.radius - margin

    def keeps_clear(self, x: float, y: float, radius: float) -> bool:
        cx, cy = self.center
        return not np.hypot(x - cx, y - cy) < self.radius + self.wall + radius

    def describe(self) -> str:
        cx, cy = self.center
        return f"- {self.name}: centre ({cx:.3f}, {cy:.3f}), radius {self.radius:.3f}"

    def model(self) -> Any:
        from vlmplan.tasks.mjcf import plate_model

        return plate_model(self)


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
