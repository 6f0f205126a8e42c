"""Moving along a joint path: Ruckig timing, the collision sweep by conservative advancement
(``docs/motion.md``), the held object carried with the hand, and the frames filmed."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from vlmplan.failures import COLLISION
from vlmplan.motion.collision import Collision, CollisionWorld
from vlmplan.motion.hand import Hand
from vlmplan.motion.plans import Plan, Rejected
from vlmplan.motion.timing import SegmentTimer
from vlmplan.tasks.scene import Scene, as_slice

SWEEP_STEP = 0.008  # m: no point of the movers moves further between two collision checks...
CLEAR_MARGIN = 0.02  # m: ...unless it is further than that from everything (MuJoCo's margin)


class Sweeper:
    """Planned motions, timed, checked and carried out on the scene: the arm moves, and the
    hand's held object with it."""

    def __init__(
        self, scene: Scene, world: CollisionWorld, timer: SegmentTimer, hand: Hand
    ) -> None:
        self.scene = scene
        self.world = world
        self.timer = timer
        self.hand = hand
        # The arm's joint positions as a view of the scene's (``piece`` writes its steps there).
        rows = as_slice(scene.arm_qadr)
        self._arm_qpos = scene.data.qpos[rows] if isinstance(rows, slice) else None
        self._step_q = np.empty(len(scene.arm_qadr))

    def film(self, plan: Plan, fps: float) -> list[np.ndarray]:
        """The executed motion as full configurations sampled every 1/fps seconds of robot
        time, for an animation of the trial (none where ``fps`` is 0)."""
        frames: list[np.ndarray] = []
        if not fps:
            return frames
        scene, hand = self.scene, self.hand
        final = scene.data.qpos.copy()
        for segment, grip, fingers in plan.moves:
            for t in np.arange(0.0, segment.duration, 1.0 / fps):
                scene.set_arm(segment.at(float(t))[0])
                scene.data.qpos[scene.finger_qadr] = fingers
                if grip is not None:
                    mujoco.mj_kinematics(scene.model, scene.data)
                    hand.set_object_pose(grip.obj, hand.tcp_pose() @ grip.tcp_to_obj)
                frames.append(scene.data.qpos.copy())
        scene.data.qpos[:] = final
        scene.data.qvel[:] = 0.0
        mujoco.mj_forward(scene.model, scene.data)
        frames.append(final)
        return frames

    def sweep(
        self, plan: Plan, path: np.ndarray, held: str | None, allowed: str | None, doing: str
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
                self.hand.grip if held is not None else None,
                scene.data.qpos[scene.finger_qadr].copy(),
            )
        )
        self.kinematics(held)
        self.world.check_mode(held, allowed, CLEAR_MARGIN)
        try:
            clearance, _ = self.world.probe()  # the start was checked as the last end
            for qa, qb in zip(path[:-1], path[1:], strict=False):
                clearance = self.piece(qa, qb, held, doing, clearance)
        finally:
            self.world.physics_mode()

    def piece(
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
        (``MoverBounds.speed``, ``accel`` and ``travel``)."""
        world, bounds = self.world, self.world.bounds
        delta = qb - qa
        travel = bounds.travel(delta)
        if travel <= 0.0:
            return clearance
        accel = bounds.accel(delta)
        speed = f_ref = -1.0  # read when first needed
        f = 0.0
        self.scene.set_arm(qa)  # at rest; the steps below write the positions only
        while f < 1.0:
            step = max(SWEEP_STEP, clearance)
            h = step / travel
            if f + h < 1.0:  # a tighter bound may reach further
                if speed < 0.0 or speed + accel * (f - f_ref) > 3.0 * speed:
                    speed, f_ref = bounds.speed(delta), f
                v = speed + accel * (f - f_ref)
                # The largest h with v h + accel h^2 / 2 <= step.
                h = max(h, 2.0 * step / (v + math.sqrt(v * v + 2.0 * accel * step)))
            f = 1.0 if f + h >= 1.0 else f + h
            self._set_arm_at(qa, delta, f)
            self.kinematics(held)
            clearance, hit = world.probe(near=clearance < CLEAR_MARGIN)
            if hit is not None:
                raise Rejected(_collision_message(hit, doing), COLLISION, hit.obstacle)
        return clearance

    def _set_arm_at(self, qa: np.ndarray, delta: np.ndarray, f: float) -> None:
        """The arm at qa + delta f, as ``scene.set_arm`` puts it there but without a temporary
        array or writing the velocities (``piece`` zeroed them)."""
        if self._arm_qpos is None:
            self.scene.set_arm(qa + delta * f)
            return
        np.multiply(delta, f, out=self._step_q)
        np.add(qa, self._step_q, out=self._arm_qpos)

    def kinematics(self, held: str | None) -> None:
        """Forward kinematics of the current configuration, the held object moved with the hand."""
        if held is not None:
            self.hand.carry()  # by the hand's pose from mj_kinematics; its geoms follow next
        mujoco.mj_kinematics(self.scene.model, self.scene.data)


def _collision_message(hit: Collision, doing: str) -> str:
    return f"collision between {hit.mover} and {hit.obstacle} while {doing}"
