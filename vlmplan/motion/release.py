"""Releasing a held object: the support under it, a clear release pose, and settling under
physics (with ``motion.release_checks``, the rejections of a release that moved things)."""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np

from vlmplan.motion.collision import Collision, CollisionWorld
from vlmplan.motion.plans import MotionStackError, Rejected, _fmt, _rot_z, _wrap
from vlmplan.tasks import layout
from vlmplan.tasks.scene import Scene

RELEASE_GAP = 0.001  # m: a released object's lowest point above its support (docs/motion.md)
SETTLE_MAX_STEPS = 300
SETTLE_MIN_STEPS = 20
SETTLE_SPEED = 0.01  # m/s: everything below this counts as at rest
SETTLE_PUSH_REACH = 0.03  # m: objects closer than this to a settling one settle too
SLIDE_TOL = 0.02  # m a released object may move while settling
TIP_TOL = 0.35  # rad of extra tilt while settling
PUSH_TOL = 0.01  # m another object may be moved by a release
LAUNCH_SPEED = 3.0  # m/s: an object this fast after a release is a solver glitch


class Release:
    """Where a released object lands, and how it comes to rest."""

    scene: Scene
    world: CollisionWorld
    release_checks: bool
    _frozen_qadr: np.ndarray
    _frozen_dadr: np.ndarray
    _object_radius: dict[str, float]
    _set_object_matrix: Callable[[str, np.ndarray], None]  # vlmplan.motion.sweep.Sweep's

    def _support_height(
        self, obj: str, x: float, y: float, theta: float, held_pose: np.ndarray
    ) -> tuple[float, str]:
        """The surface under the object's footprint at (x, y): a receptacle's floor or the table."""
        spec = self.scene.task.object(obj)
        yaw = math.atan2(held_pose[1, 0], held_pose[0, 0])
        rot = _rot_z(_wrap(theta - yaw)) @ held_pose[:3, :3]
        xy = (spec.hull_points() @ rot.T)[:, :2] + np.array([x, y])
        for rec in self.scene.task.receptacles:
            if bool(np.all(rec.contains_xy(xy))):
                return layout.TABLE_TOP_Z + rec.floor, f"in the {rec.name}"
            if bool(np.any(rec.contains_xy(xy, margin=-rec.wall))):
                raise Rejected(
                    f"{obj} would land on the rim of the {rec.name} at ({_fmt(x)}, {_fmt(y)}): "
                    f"its footprint is not fully inside"
                )
        return layout.TABLE_TOP_Z, "on the table"

    def _check_release_clear(
        self, obj: str, obj_target: np.ndarray, x: float, y: float, where: str
    ) -> None:
        scene = self.scene
        snap_obj = scene.data.qpos[scene.obj_qadr[obj] : scene.obj_qadr[obj] + 7].copy()
        self._set_object_matrix(obj, obj_target)
        self.world.check_mode(held=obj)
        # Only the object matters here: move the robot's geoms out of the way by ignoring them.
        hit = self._object_collision(obj)
        scene.data.qpos[scene.obj_qadr[obj] : scene.obj_qadr[obj] + 7] = snap_obj
        if hit is not None:
            other = hit.obstacle
            if other.startswith("the "):
                raise Rejected(f"{obj} would collide with {other} at ({_fmt(x)}, {_fmt(y)})")
            raise Rejected(f"{obj} would overlap {other} at ({_fmt(x)}, {_fmt(y)})")

    def _object_collision(self, obj: str) -> Collision | None:
        m, d = self.scene.model, self.scene.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        mask = self.world.object_geoms[obj]
        worst = None
        for i in range(d.ncon):
            c = d.contact[i]
            if c.dist >= -0.0005:
                continue
            g1, g2 = int(c.geom1), int(c.geom2)
            if mask[g1] or mask[g2]:
                other = g2 if mask[g1] else g1
                if self.world.robot_geoms[other]:
                    continue
                if worst is None or -c.dist > worst.depth:
                    worst = Collision(obj, self.world.geom_label[other], float(-c.dist))
        return worst

    def _settle(self, obj: str, obj_target: np.ndarray, x: float, y: float) -> None:
        """Let the released object come to rest under physics, with the robot held still. With
        release checks, the objects it cannot reach before a check would reject the place
        (``_settling_objects``) are held still too; without, every object settles."""
        scene = self.scene
        m, d = scene.model, scene.data
        active = (
            self._settling_objects(obj) if self.release_checks else list(scene.task.object_names)
        )
        self.world.settle_mode(active)
        before = {name: np.array(scene.object_pose(name).pos) for name in scene.task.object_names}
        tilt0 = scene.object_pose(obj).tilt
        still = [n for n in scene.task.object_names if n not in active]
        frozen_qadr = np.concatenate(
            [self._frozen_qadr, *(np.arange(7) + scene.obj_qadr[n] for n in still)]
        )
        frozen_dadr = np.concatenate(
            [self._frozen_dadr, *(np.arange(6) + scene.obj_dadr[n] for n in still)]
        )
        linear = np.array([scene.obj_dadr[n] + k for n in active for k in range(3)])
        frozen_q = d.qpos[frozen_qadr].copy()
        d.qvel[:] = 0.0
        d.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(m, d)
        for step in range(SETTLE_MAX_STEPS):
            mujoco.mj_step(m, d)
            d.qpos[frozen_qadr] = frozen_q
            d.qvel[frozen_dadr] = 0.0
            if step >= SETTLE_MIN_STEPS and step % 5 == 0:
                v = d.qvel[linear].reshape(-1, 3)
                speed = float(np.sqrt((v * v).sum(axis=1)).max())
                if not math.isfinite(speed):
                    raise MotionStackError(
                        "the simulation became unstable (non-finite velocities) after a release"
                    )
                if speed > LAUNCH_SPEED:
                    raise MotionStackError(
                        f"an object was launched at {speed:.1f} m/s after a release (solver glitch)"
                    )
                if speed < SETTLE_SPEED:
                    break
        self.world.physics_mode()
        if not np.all(np.isfinite(d.qpos)):
            raise MotionStackError(
                "the simulation became unstable (non-finite state) after a release"
            )
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        if not self.release_checks:
            return  # where physics put it: the next state text says where that is
        after = scene.object_pose(obj)
        slid = float(np.hypot(after.pos[0] - obj_target[0, 3], after.pos[1] - obj_target[1, 3]))
        if after.tilt - tilt0 > TIP_TOL:
            raise Rejected(f"{obj} would tip over after release at ({_fmt(x)}, {_fmt(y)})")
        if slid > SLIDE_TOL:
            raise Rejected(
                f"{obj} would slide {slid * 100:.0f} cm after release at ({_fmt(x)}, {_fmt(y)})"
            )
        for name, pos in before.items():
            if (
                name != obj
                and float(np.linalg.norm(np.asarray(scene.object_pose(name).pos) - pos)) > PUSH_TOL
            ):
                raise Rejected(f"placing {obj} at ({_fmt(x)}, {_fmt(y)}) would push {name}")

    def _settling_objects(self, obj: str) -> list[str]:
        """The released object and every object that could be touched while it settles: those
        its bounding sphere could reach if it slid SLIDE_TOL and fell over (its centre moves
        at most its radius more), with SETTLE_PUSH_REACH to spare, then, in turn, those within
        SETTLE_PUSH_REACH of one already in (a pushed neighbour moves at most PUSH_TOL before
        the place is rejected). The others are held still while it settles, like the robot."""
        scene = self.scene
        names = scene.task.object_names
        centre = {n: np.array(scene.object_pose(n).pos) for n in names}
        radius = self._object_radius
        reach = 2.0 * radius[obj] + SLIDE_TOL + SETTLE_PUSH_REACH
        active = [obj] + [
            n
            for n in names
            if n != obj and float(np.linalg.norm(centre[n] - centre[obj])) - radius[n] < reach
        ]
        rest = [n for n in names if n not in active]
        while near := [
            n
            for n in rest
            if any(
                float(np.linalg.norm(centre[n] - centre[a])) - radius[n] - radius[a]
                < SETTLE_PUSH_REACH
                for a in active[1:]
            )
        ]:
            active += near
            rest = [n for n in rest if n not in near]
        return active
