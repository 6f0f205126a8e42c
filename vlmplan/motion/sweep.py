"""Moving along a joint path: Ruckig timing, the collision sweep by conservative advancement
(``docs/motion.md``), the held object carried with the hand, and the frames filmed."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from vlmplan.motion.collision import Collision, CollisionWorld
from vlmplan.motion.plans import Rejected, _Grip, _mat_to_quat, _Plan, _pose
from vlmplan.motion.timing import SegmentTimer
from vlmplan.tasks.scene import Scene, quat_to_mat

SWEEP_STEP = 0.008  # m: no point of the movers moves further between two collision checks...
CLEAR_MARGIN = 0.02  # m: ...unless it is further than that from everything (MuJoCo's margin)


class Sweep:
    """A planned motion, checked and carried out on the scene."""

    scene: Scene
    world: CollisionWorld
    timer: SegmentTimer
    grip: _Grip | None
    film_fps: float
    last_frames: list[np.ndarray]
    _tcp_body: int

    def _film(self, plan: _Plan) -> None:
        """With ``film_fps`` set, keep the executed motion as full configurations sampled every
        1/fps seconds of robot time (``last_frames``), for an animation of the trial."""
        self.last_frames = []
        if not self.film_fps:
            return
        scene = self.scene
        final = scene.data.qpos.copy()
        for segment, grip, fingers in plan.moves:
            for t in np.arange(0.0, segment.duration, 1.0 / self.film_fps):
                scene.set_arm(segment.at(float(t))[0])
                scene.data.qpos[scene.finger_qadr] = fingers
                if grip is not None:
                    mujoco.mj_kinematics(scene.model, scene.data)
                    self._set_object_matrix(grip.obj, self._tcp_pose() @ grip.tcp_to_obj)
                self.last_frames.append(scene.data.qpos.copy())
        scene.data.qpos[:] = final
        scene.data.qvel[:] = 0.0
        mujoco.mj_forward(scene.model, scene.data)
        self.last_frames.append(final)

    def _sweep(
        self, plan: _Plan, path: np.ndarray, held: str | None, allowed: str | None, doing: str
    ) -> None:
        """Time the joint path and collision-check it piece by piece: between two checks no
        point of the movers travels further than SWEEP_STEP, or than its clearance at the last
        check where that is more (it cannot touch anything on the way)."""
        segment = self.timer.path(path)
        plan.segments.append(segment)
        scene = self.scene
        plan.moves.append(
            (
                segment,
                self.grip if held is not None else None,
                scene.data.qpos[scene.finger_qadr].copy(),
            )
        )
        self._kinematics(held)
        self.world.check_mode(held, allowed, CLEAR_MARGIN)
        try:
            clearance, _ = self.world.probe()  # the start was checked as the last end
            for qa, qb in zip(path[:-1], path[1:], strict=False):
                clearance = self._sweep_piece(qa, qb, held, doing, clearance)
        finally:
            self.world.physics_mode()

    def _sweep_piece(
        self,
        qa: np.ndarray,
        qb: np.ndarray,
        held: str | None,
        doing: str,
        clearance: float,
    ) -> float:
        """Conservative advancement from qa (the current configuration, ``clearance`` away from
        every obstacle) to qb along the straight joint-space line; returns qb's clearance.

        The next check comes after any point of the movers has moved as far as the clearance
        (nothing can be touched on the way), or SWEEP_STEP where that is more; each check
        reads the clearance again (``CollisionWorld.probe``) and rejects a penetration. How far
        points move comes from bounds on their speed and acceleration along the line
        (``CollisionWorld.speed``, ``accel`` and ``travel``)."""
        world = self.world
        delta = qb - qa
        travel = world.travel(delta)
        if travel <= 0.0:
            return clearance
        accel = world.accel(delta)
        speed = f_ref = -1.0  # read when first needed
        f = 0.0
        while f < 1.0:
            step = max(SWEEP_STEP, clearance)
            h = step / travel
            if f + h < 1.0:  # a tighter bound may reach further
                if speed < 0.0 or speed + accel * (f - f_ref) > 3.0 * speed:
                    speed, f_ref = world.speed(delta), f
                v = speed + accel * (f - f_ref)
                # The largest h with v h + accel h^2 / 2 <= step.
                h = max(h, 2.0 * step / (v + math.sqrt(v * v + 2.0 * accel * step)))
            f = 1.0 if f + h >= 1.0 else f + h
            self.scene.set_arm(qa + delta * f)
            self._kinematics(held)
            clearance, hit = world.probe(near=clearance < CLEAR_MARGIN)
            if hit is not None:
                raise Rejected(self._collision_message(hit, doing))
        return clearance

    def _kinematics(self, held: str | None) -> None:
        """Forward kinematics of the current configuration, the held object moved with the hand."""
        if held is not None:
            self._carry()  # from the hand's pose by mj_kinematics; the object's geoms follow next
        mujoco.mj_kinematics(self.scene.model, self.scene.data)

    def _tcp_pose(self) -> np.ndarray:
        d = self.scene.data
        return _pose(
            d.site_xpos[self.scene.tcp_site].copy(),
            d.site_xmat[self.scene.tcp_site].reshape(3, 3).copy(),
        )

    def _object_pose_matrix(self, obj: str) -> np.ndarray:
        a = self.scene.obj_qadr[obj]
        q = self.scene.data.qpos
        return _pose(q[a : a + 3].copy(), quat_to_mat(q[a + 3 : a + 7]))

    def _set_object_matrix(self, obj: str, pose: np.ndarray) -> None:
        self.scene.set_object_pose(obj, pose[:3, 3], _mat_to_quat(pose[:3, :3]))

    def _carry(self) -> None:
        """Move the held object rigidly with the hand (by the hand's pose from mj_kinematics)."""
        grip = self.grip
        assert grip is not None
        scene = self.scene
        d = scene.data
        mujoco.mj_kinematics(scene.model, d)
        body_quat = d.xquat[self._tcp_body]
        a = scene.obj_qadr[grip.obj]
        pos = d.qpos[a : a + 3]
        mujoco.mju_rotVecQuat(pos, grip.body_pos, body_quat)
        pos += d.xpos[self._tcp_body]
        mujoco.mju_mulQuat(d.qpos[a + 3 : a + 7], body_quat, grip.body_quat)
        v = scene.obj_dadr[grip.obj]
        d.qvel[v : v + 6] = 0.0

    @staticmethod
    def _collision_message(hit: Collision, doing: str) -> str:
        return f"collision between {hit.mover} and {hit.obstacle} while {doing}"
