"""The pick/place executor: plan a collision-checked, Ruckig-timed motion, then execute it, or
reject the action before any motion with the scene exactly as it was.

Every action is simulated on the live scene from a snapshot; a rejection restores the snapshot
bit for bit. Grasps are top-down. The held object moves rigidly with the hand; a released
object settles under MuJoCo physics and its resting pose is read back (``docs/motion.md``).
The parts: the approach search (``approach``), moving along a path (``sweep``), releasing
(``release``), the values they pass each other (``plans``).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import TypeVar

import mujoco
import numpy as np

from vlmplan.motion.approach import TRAVEL_Z, Approach
from vlmplan.motion.collision import CollisionWorld
from vlmplan.motion.gripper import (
    FINGER_MARGIN,
    GRASP_DEPTH,
    MAX_HALF_OPENING,
    RELEASE_OPENING,
    TIP_BELOW_TCP,
)
from vlmplan.motion.kinematics import PandaKinematics, kinematics_for
from vlmplan.motion.plans import (
    ActionOutcome,
    MotionStackError,
    Rejected,
    _Candidates,
    _fmt,
    _Grip,
    _Plan,
    _pose,
    _rot_z,
    _wrap,
)
from vlmplan.motion.release import RELEASE_GAP, Release
from vlmplan.motion.sweep import SWEEP_STEP, Sweep
from vlmplan.motion.timing import SegmentTimer, TimingError
from vlmplan.tasks.scene import Scene, SceneState

log = logging.getLogger(__name__)
T = TypeVar("T")

GRIPPER_ACTUATION_S = 0.5  # robot time to close or open the gripper
THETA_LIMIT = 3.15  # the prompts give theta in [-3.14, 3.14]

__all__ = [
    "SWEEP_STEP",
    "TRAVEL_Z",
    "ActionOutcome",
    "MotionExecutor",
    "MotionStackError",
    "Rejected",
    "_Candidates",
]


class MotionExecutor(Approach, Sweep, Release):
    """Executes ``pick`` and ``place`` on a :class:`Scene`."""

    def __init__(
        self,
        scene: Scene,
        kinematics: PandaKinematics | None = None,
        timer: SegmentTimer | None = None,
        release_checks: bool = False,
    ):
        self.scene = scene
        # False (the study's semantics): a released object settles where physics puts it and the
        # place succeeds. True (stricter): a release after which the object tips, slides or
        # pushes a neighbour is rejected and rolled back (``motion.release_checks``).
        self.release_checks = release_checks
        self.kin = kinematics or kinematics_for(scene.task)
        self.timer = timer or SegmentTimer()
        self.world = CollisionWorld(scene)
        self.grip: _Grip | None = None
        self.film_fps = 0.0  # > 0: keep each executed action's motion as frames
        self.last_frames: list[np.ndarray] = []
        self._tcp_body = int(scene.model.site_bodyid[scene.tcp_site])
        self._above_z_used = TRAVEL_Z  # the height of the last above poses solved
        self._frozen_qadr = np.concatenate([scene.arm_qadr, scene.finger_qadr])
        self._frozen_dadr = np.concatenate([scene.arm_dadr, scene.finger_dadr])
        # Bounding radius of each object about its origin (for ``_settling_objects``).
        self._object_radius = {
            o.name: float(np.linalg.norm(o.hull_points(), axis=1).max()) for o in scene.task.objects
        }

    def reset(self) -> None:
        """Forget the grip; call after ``scene.reset``."""
        self.grip = None
        self.world.physics_mode()

    def state(self) -> SceneState:
        """A frozen copy of the scene and the grip, for planners to read (never the live one)."""
        data = self.scene.data
        qpos, qvel = data.qpos.copy(), data.qvel.copy()
        qpos.setflags(write=False)
        qvel.setflags(write=False)
        return SceneState(
            self.scene.task.id, qpos, qvel, self.scene.held, self.grip, self.release_checks
        )

    # -- public API ----------------------------------------------------------------------------
    def execute(
        self, name: str, objects: Sequence[str], params: Mapping[str, float]
    ) -> ActionOutcome:
        """Run one primitive action as the planner wrote it."""
        if name == "pick":
            if len(objects) != 1 or params:
                return ActionOutcome(
                    False, "pick takes exactly one object and no parameters: pick(['obj'], {})"
                )
            return self.pick(objects[0])
        if name == "place":
            if len(objects) != 1:
                return ActionOutcome(
                    False,
                    "place takes exactly one object: place(['obj'], {'x': .., 'y': .., 'theta': ..})",
                )
            missing = [k for k in ("x", "y", "theta") if k not in params]
            extra = sorted(set(params) - {"x", "y", "theta"})
            if missing or extra:
                what = (f"missing {', '.join(missing)}" if missing else "") + (
                    "; " if missing and extra else ""
                )
                what += f"unknown parameter {', '.join(extra)}" if extra else ""
                return ActionOutcome(False, f"place needs exactly x, y and theta: {what}")
            return self.place(objects[0], params["x"], params["y"], params["theta"])
        return ActionOutcome(False, f"unknown action {name!r}: the robot can only pick and place")

    def pick(self, obj: str) -> ActionOutcome:
        return self._run(lambda: self._pick(obj))

    def place(self, obj: str, x: float, y: float, theta: float) -> ActionOutcome:
        return self._run(lambda: self._place(obj, float(x), float(y), float(theta)))

    # -- the frame around every action ---------------------------------------------------------
    def _run(self, body: Callable[[], tuple[str, float]]) -> ActionOutcome:
        start = time.perf_counter()
        snap = self.scene.snapshot()
        grip = self.grip
        try:
            feedback, robot_s = body()
            return ActionOutcome(True, feedback, robot_s, time.perf_counter() - start)
        except Rejected as why:
            self._restore(snap, grip)
            return ActionOutcome(False, str(why), 0.0, time.perf_counter() - start)
        except (MotionStackError, TimingError, FloatingPointError, np.linalg.LinAlgError) as err:
            self._restore(snap, grip)
            log.warning("motion stack failure: %s", err)
            return ActionOutcome(
                False, f"motion stack failure: {err}", 0.0, time.perf_counter() - start, True
            )
        except Exception as err:  # a bug or a library fault is never the planner's doing
            self._restore(snap, grip)
            log.exception("internal error in the executor")
            return ActionOutcome(
                False,
                f"internal error in the motion stack: {type(err).__name__}: {err}",
                0.0,
                time.perf_counter() - start,
                True,
            )

    def _first_motion(
        self, candidates: Iterable[T], motion: Callable[[T], _Plan], undo: Callable[[], None]
    ) -> _Plan:
        """The motion of the first candidate (best first) that plans without a rejection,
        filmed; after each rejected one, ``undo`` puts the arm back. All rejected: the last
        rejection is the planner's feedback."""
        last: Rejected | None = None
        for candidate in candidates:
            try:
                plan = motion(candidate)
            except Rejected as why:
                last = why
                undo()
                continue
            self._film(plan)
            return plan
        assert last is not None
        raise last

    def _restore(self, snap: tuple[np.ndarray, np.ndarray, str | None], grip: _Grip | None) -> None:
        self.world.physics_mode()
        self.scene.restore(snap)
        self.grip = grip

    # -- pick ----------------------------------------------------------------------------------
    def _pick(self, obj: str) -> tuple[str, float]:
        scene = self.scene
        if obj not in scene.obj_qadr:
            raise Rejected(
                f"unknown object '{obj}'; the objects are: {', '.join(scene.task.object_names)}"
            )
        if scene.held is not None:
            raise Rejected(f"already holding {scene.held}; place it before picking {obj}")
        spec = scene.task.object(obj)
        pts = scene.object_world_points(obj)
        pose = scene.object_pose(obj)
        center = np.asarray(pose.pos)
        top = float(pts[:, 2].max())
        height = top - float(pts[:, 2].min())
        suction = spec.width >= 2 * MAX_HALF_OPENING
        if suction:
            half_open, grasp_z = MAX_HALF_OPENING, top + TIP_BELOW_TCP - 0.001
        else:
            half_open = min(MAX_HALF_OPENING, spec.width / 2 + FINGER_MARGIN)
            grasp_z = top - min(GRASP_DEPTH, 0.5 * height)
        grasp_xyz = np.array([center[0], center[1], grasp_z])
        yaws = self._grasp_yaws(obj, pose.yaw)
        q0 = scene.arm_q()
        candidates = self._approach_candidates(grasp_xyz, yaws, q0)
        if not candidates:
            raise Rejected(
                f"{obj} is unreachable at ({_fmt(center[0])}, {_fmt(center[1])}): no top-down arm configuration reaches it"
            )

        def undo() -> None:
            self.scene.set_arm(q0)
            self.scene.set_fingers(MAX_HALF_OPENING)

        plan = self._first_motion(
            candidates, lambda c: self._pick_motion(obj, q0, c[1], half_open, suction), undo
        )
        return f"picked {obj}", plan.duration + GRIPPER_ACTUATION_S

    def _pick_motion(
        self, obj: str, q0: np.ndarray, vertical: np.ndarray, half_open: float, suction: bool
    ) -> _Plan:
        scene = self.scene
        plan = _Plan()
        scene.set_fingers(half_open)
        self._sweep(
            plan, np.stack([q0, vertical[-1]]), held=None, allowed=None, doing=f"moving above {obj}"
        )
        self._sweep(
            plan, vertical[::-1], held=None, allowed=obj, doing=f"descending to grasp {obj}"
        )
        spec = scene.task.object(obj)
        scene.set_fingers(MAX_HALF_OPENING if suction else spec.width / 2)
        mujoco.mj_kinematics(scene.model, scene.data)
        tcp = self._tcp_pose()
        obj_pose = self._object_pose_matrix(obj)
        d = scene.data
        a, body = scene.obj_qadr[obj], self._tcp_body
        body_pos, body_quat, inverse = np.empty(3), np.empty(4), np.empty(4)
        mujoco.mju_negQuat(inverse, d.xquat[body])
        mujoco.mju_rotVecQuat(body_pos, d.qpos[a : a + 3] - d.xpos[body], inverse)
        mujoco.mju_mulQuat(body_quat, inverse, d.qpos[a + 3 : a + 7])
        self.grip = _Grip(
            obj, np.linalg.inv(tcp) @ obj_pose, half_open, suction, body_pos, body_quat
        )
        scene.held = obj
        self._sweep(plan, vertical, held=obj, allowed=None, doing=f"lifting {obj}")
        self.world.physics_mode()
        return plan

    # -- place ---------------------------------------------------------------------------------
    def _place(self, obj: str, x: float, y: float, theta: float) -> tuple[str, float]:
        scene = self.scene
        task = scene.task
        if obj not in scene.obj_qadr:
            raise Rejected(
                f"unknown object '{obj}'; the objects are: {', '.join(task.object_names)}"
            )
        if scene.held is None:
            raise Rejected(f"not holding {obj}; pick it before placing it")
        if scene.held != obj:
            raise Rejected(f"not holding {obj}: the robot is holding {scene.held}")
        lo, hi = task.place_range
        for key, value, (a, b) in (
            ("x", x, (lo, hi)),
            ("y", y, (lo, hi)),
            ("theta", theta, (-THETA_LIMIT, THETA_LIMIT)),
        ):
            if not math.isfinite(value) or not a <= value <= b:
                raise Rejected(f"parameter out of range: {key}={value} is outside [{a:g}, {b:g}]")
        assert self.grip is not None
        grip = self.grip
        # Where the object would be released: upright as it hangs, at yaw theta.
        held_pose = self._object_pose_matrix(obj)
        held_yaw = math.atan2(held_pose[1, 0], held_pose[0, 0])
        spec = task.object(obj)
        variants = [k * math.pi / 2 for k in range(4)] if spec.geometry.round else [0.0, math.pi]
        local_pts = spec.hull_points()
        support, where = self._support_height(obj, x, y, theta, held_pose)
        candidates = []
        for v in variants:
            rot = _rot_z(_wrap(theta + v - held_yaw)) @ held_pose[:3, :3]
            pts = local_pts @ rot.T
            z = support + RELEASE_GAP - float(pts[:, 2].min())
            obj_target = _pose(np.array([x, y, z]), rot)
            tcp_target = obj_target @ np.linalg.inv(grip.tcp_to_obj)
            candidates.append((obj_target, tcp_target))
        # The object at its release pose must not overlap anything.
        self._check_release_clear(obj, candidates[0][0], x, y, where)
        q0 = scene.arm_q()
        solved = self._release_candidates(candidates, q0)
        if not solved:
            raise Rejected(
                f"{obj} is unreachable at ({_fmt(x)}, {_fmt(y)}): no top-down arm configuration reaches it"
            )
        plan = self._first_motion(
            solved,
            lambda c: self._place_motion(obj, q0, c[1], c[0], x, y),
            lambda: self._restore_hold(q0, grip),
        )
        return f"placed {obj} at ({_fmt(x)}, {_fmt(y)})", plan.duration + GRIPPER_ACTUATION_S

    def _restore_hold(self, q0: np.ndarray, grip: _Grip) -> None:
        self.scene.set_arm(q0)
        self.scene.set_fingers(
            MAX_HALF_OPENING if grip.suction else self.scene.task.object(grip.obj).width / 2
        )
        self.scene.held = grip.obj
        self.grip = grip
        self._carry()

    def _release_candidates(
        self, candidates: list[tuple[np.ndarray, np.ndarray]], q0: np.ndarray
    ) -> _Candidates:
        found = self._vertical_paths([tcp for _, tcp in candidates], q0, candidates[0][1][:3, 3])
        return found.map(lambda c: (candidates[c[0]][0], c[1]))

    def _place_motion(
        self,
        obj: str,
        q0: np.ndarray,
        vertical: np.ndarray,
        obj_target: np.ndarray,
        x: float,
        y: float,
    ) -> _Plan:
        scene = self.scene
        grip = self.grip
        assert grip is not None
        plan = _Plan()
        carry = f"carrying {obj} to ({_fmt(x)}, {_fmt(y)})"
        self._sweep(plan, np.stack([q0, vertical[-1]]), held=obj, allowed=None, doing=carry)
        self._sweep(plan, vertical[::-1], held=obj, allowed=None, doing=f"lowering {obj}")
        # Release: the object becomes an obstacle; the fingers open and the hand lifts away.
        scene.held = None
        self.grip = None
        spec = scene.task.object(obj)
        scene.set_fingers(
            MAX_HALF_OPENING
            if grip.suction
            else min(MAX_HALF_OPENING, spec.width / 2 + RELEASE_OPENING)
        )
        self._sweep(plan, vertical, held=None, allowed=obj, doing=f"retreating from {obj}")
        self._settle(obj, obj_target, x, y)
        return plan
