"""The pick/place executor: plan a collision-checked, Ruckig-timed motion, then execute it, or
reject the action before any motion with the scene exactly as it was.

Every action is simulated on the live scene from a snapshot; a rejection restores the snapshot
bit for bit. Grasps are top-down. The held object moves rigidly with the hand; a released
object settles under MuJoCo physics and its resting pose is read back (``docs/motion.md``).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from vlmplan.motion.collision import Collision, CollisionWorld
from vlmplan.motion.gripper import (
    FINGER_MARGIN,
    GRASP_DEPTH,
    MAX_HALF_OPENING,
    RELEASE_OPENING,
    TIP_BELOW_TCP,
    grasp_yaw_candidates,
)
from vlmplan.motion.kinematics import PandaKinematics, kinematics_for, top_down_pose
from vlmplan.motion.timing import Segment, SegmentTimer, TimingError
from vlmplan.tasks import layout
from vlmplan.tasks.scene import Scene, SceneState, quat_to_mat

log = logging.getLogger(__name__)

TRAVEL_Z = layout.TABLE_TOP_Z + 0.28  # TCP height for moves between objects
APPROACH_CLEARANCE = 0.10  # above the grasp or release pose, when TRAVEL_Z is out of reach
RELEASE_GAP = 0.001  # m: a released object's lowest point above its support (docs/motion.md)
SWEEP_STEP = 0.008  # m: no point of the movers moves further between two collision checks...
CLEAR_MARGIN = 0.02  # m: ...unless it is further than that from everything (MuJoCo's margin)
VERTICAL_STEP = 0.05  # m between IK levels of a vertical approach or lift
VERTICAL_TOL = 0.004  # m the hand may stray from the vertical line between levels
QUICK_IK_ITERATIONS = 6  # a first IK pass for the above poses (see _above_solutions)...
QUICK_TURN_EXCESS = 0.5  # rad: ...of the candidates whose turned seed is this near the limits
GRIPPER_ACTUATION_S = 0.5  # robot time to close or open the gripper
SETTLE_MAX_STEPS = 300
SETTLE_MIN_STEPS = 20
SETTLE_SPEED = 0.01  # m/s: everything below this counts as at rest
SETTLE_PUSH_REACH = 0.03  # m: objects closer than this to a settling one settle too
SLIDE_TOL = 0.02  # m a released object may move while settling
TIP_TOL = 0.35  # rad of extra tilt while settling
PUSH_TOL = 0.01  # m another object may be moved by a release
LAUNCH_SPEED = 3.0  # m/s: an object this fast after a release is a solver glitch
THETA_LIMIT = 3.15  # the prompts give theta in [-3.14, 3.14]


class MotionStackError(RuntimeError):
    """The simulator or the motion stack failed (not the plan): the trial becomes invalid."""


@dataclass(frozen=True)
class ActionOutcome:
    """What happened to one action: executed or rejected, and why, in words for the planner."""

    success: bool
    feedback: str
    robot_s: float = 0.0  # duration of the executed trajectories
    motion_s: float = 0.0  # wall time spent planning and checking
    system_error: bool = False  # the motion stack itself failed: the trial is invalid


@dataclass
class _Grip:
    """How the held object sits in the hand."""

    obj: str
    tcp_to_obj: np.ndarray  # 4x4, object pose in the TCP frame
    half_opening: float
    suction: bool
    # The same, in the frame of the TCP's body (for ``MotionExecutor._carry``).
    body_pos: np.ndarray
    body_quat: np.ndarray


@dataclass
class _Plan:
    segments: list[Segment] = field(default_factory=list)
    # For animations: each segment with what the hand held and how open the fingers were.
    moves: list[tuple[Segment, _Grip | None, np.ndarray]] = field(default_factory=list)

    @property
    def duration(self) -> float:
        return sum(s.duration for s in self.segments)


def _pose(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, pos
    return out


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _mat_to_quat(rot: np.ndarray) -> np.ndarray:
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, rot.reshape(-1))
    return quat


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _fmt(v: float) -> str:
    return f"{v:.3f}"


class _Candidates:
    """Motion candidates best first: ``first``, then, only if asked for after those (they all
    failed), the ones ``more`` computes."""

    def __init__(self, first: list, more=None, convert=None) -> None:
        self.first, self._more, self._convert = first, more, convert or (lambda c: c)
        self._rest: list | None = None if more is not None else []

    def map(self, convert) -> _Candidates:
        inner = self._convert
        mapped = _Candidates(self.first, self._more, lambda c: convert(inner(c)))
        mapped._rest = self._rest
        return mapped

    def _late(self) -> list:
        if self._rest is None:
            assert self._more is not None
            self._rest = self._more()
        return self._rest

    def __bool__(self) -> bool:
        return bool(self.first) or bool(self._late())

    def __iter__(self):
        for c in self.first:
            yield self._convert(c)
        for c in self._late():
            yield self._convert(c)


class Rejected(Exception):
    """Internal: the action cannot be done; the message is the planner's feedback."""


class MotionExecutor:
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
    def _run(self, body) -> ActionOutcome:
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

    def _restore(self, snap, grip: _Grip | None) -> None:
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
        last: Rejected | None = None
        for _, vertical in candidates:
            try:
                plan = self._pick_motion(obj, q0, vertical, half_open, suction)
            except Rejected as why:
                last = why
                self.scene.set_arm(q0)
                self.scene.set_fingers(MAX_HALF_OPENING)
                continue
            self._film(plan)
            return f"picked {obj}", plan.duration + GRIPPER_ACTUATION_S
        assert last is not None
        raise last

    def _grasp_yaws(self, obj: str, obj_yaw: float) -> list[float]:
        """Closing-axis yaws that grip the object across a side that fits, each with its twin
        (the hand turned half a turn), so the wrist can take whichever its limits allow."""
        yaws = []
        for b in grasp_yaw_candidates(self.scene.task.object(obj), obj_yaw):
            yaws += [_wrap(b), _wrap(b + math.pi)]
        return yaws

    def _approach_candidates(self, xyz: np.ndarray, yaws: list[float], q0: np.ndarray):
        """For each yaw that IK reaches: the vertical path from the grasp pose up to the travel
        height, as joint waypoints (bottom first), best candidate first."""
        poses = [top_down_pose(xyz, yaw) for yaw in yaws]
        return self._vertical_paths(poses, q0, xyz).map(lambda c: (yaws[c[0]], c[1]))

    def _vertical_paths(self, low_poses: list[np.ndarray], q0: np.ndarray, xyz: np.ndarray):
        """IK above each pose (seeded from q0), then at levels down to the pose every
        VERTICAL_STEP, all in one batch seeded from the candidate's above solution moved
        along its vertical (``PandaKinematics.vertical_rates``), so the hand moves on a
        straight vertical line between the levels."""
        found, rest = self._above_solutions(low_poses, q0, xyz)
        top_z = float(self._above_z_used)
        first = self._levels(low_poses, found, q0, top_z) if found else []
        if rest is None:
            return _Candidates(first)

        def more() -> list:
            self._above_z_used = top_z
            late = rest()
            return self._levels(low_poses, late, q0, top_z) if late else []

        return _Candidates(first, more)

    def _levels(self, low_poses, found, q0: np.ndarray, top_z: float) -> list:
        """The vertical paths of the candidates ``found`` (index, above solution), best first."""
        targets, seeds, owners = [], [], []
        along = self.kin.vertical_rates(np.stack([q for _, q in found]))
        for (i, q_above), rate in zip(found, along, strict=True):
            pose = low_poses[i]
            n = max(2, math.ceil((top_z - pose[2, 3]) / VERTICAL_STEP) + 1)
            for z in np.linspace(pose[2, 3], top_z, n):
                level = pose.copy()
                level[2, 3] = z
                targets.append(level)
                seeds.append(np.clip(q_above + rate * (z - top_z), self.kin.lower, self.kin.upper))
                owners.append(i)
        sol = self.kin.solve(np.stack(targets), np.stack(seeds))
        owners_arr = np.asarray(owners)
        out = []
        for i, _ in found:
            rows = np.flatnonzero(owners_arr == i)
            path = self._straighten(sol.q[rows], low_poses[i]) if sol.ok[rows].all() else None
            if (
                path is None
            ):  # a hard case (near the base, a joint at its limit): walk level by level
                path = self._walk_down(
                    low_poses[i], sol.q[rows[-1]] if sol.ok[rows[-1]] else seeds[rows[-1]]
                )
            if path is not None:
                out.append((i, path))
        out.sort(
            key=lambda c: float(np.abs(c[1][-1] - q0).sum() + np.abs(c[1][0] - c[1][-1]).sum())
        )
        return out

    def _walk_down(self, pose: np.ndarray, q_top: np.ndarray) -> np.ndarray | None:
        """Solve the vertical levels one at a time from the top, each seeded by the one above."""
        top_z = float(self._above_z_used)
        n = max(2, math.ceil((top_z - pose[2, 3]) / (VERTICAL_STEP / 2)) + 1)
        path = [q_top]
        for z in np.linspace(top_z, pose[2, 3], n)[1:]:
            level = pose.copy()
            level[2, 3] = z
            sol = self.kin.solve(level[None], path[-1][None])
            if not sol.ok[0]:
                return None
            path.append(sol.q[0])
        return self._straighten(np.stack(path[::-1]), pose)

    def _tcp_xyz(self, qs: np.ndarray) -> np.ndarray:
        """TCP positions for joint vectors, by MuJoCo's forward kinematics (the arm is restored)."""
        m, d = self.scene.model, self.scene.data
        keep = self.scene.arm_q()
        out = np.empty((len(qs), 3))
        for k, q in enumerate(qs):
            self.scene.set_arm(q)
            mujoco.mj_kinematics(m, d)
            out[k] = d.site_xpos[self.scene.tcp_site]
        self.scene.set_arm(keep)
        return out

    def _straighten(self, path: np.ndarray, pose: np.ndarray) -> np.ndarray | None:
        """Subdivide pieces whose joint-space midpoint strays from the vertical line through
        ``pose`` (the Panda is redundant: big joint changes near the base can bow the path)."""
        for _ in range(5):
            mids = 0.5 * (path[:-1] + path[1:])
            stray = np.hypot(*(self._tcp_xyz(mids)[:, :2] - pose[:2, 3]).T)
            bad = np.flatnonzero(stray > VERTICAL_TOL)
            if bad.size == 0:
                return path
            ends = self._tcp_xyz(path)
            targets = []
            for k in bad:
                level = pose.copy()
                level[2, 3] = 0.5 * (ends[k, 2] + ends[k + 1, 2])
                targets.append(level)
            sol = self.kin.solve(np.stack(targets), mids[bad])
            if not sol.ok.all():
                return None
            path = np.insert(path, bad + 1, sol.q, axis=0)
        return None

    def _above_solutions(self, low_poses: list[np.ndarray], q0: np.ndarray, xyz: np.ndarray):
        """IK above each pose, at the travel height, or just above the pose where that fails:
        the solutions found, and where some rows are still unsolved, a function that solves
        them (``None`` otherwise).

        A first pass gives each row QUICK_IK_ITERATIONS from its turned seed: most candidates
        converge by then, and the others (often a twin the wrist cannot turn to) would hold the
        whole batch to the stall limit. Rows whose turned seed lies more than QUICK_TURN_EXCESS
        beyond a joint limit (a turn the wrist cannot make; 2 of 56 such rows converged in the
        motion benchmark) are left out of it. The rest are solved only if every quick candidate
        fails."""
        heights = (max(TRAVEL_Z, xyz[2] + APPROACH_CLEARANCE), xyz[2] + APPROACH_CLEARANCE)
        for z in heights:
            targets = []
            for pose in low_poses:
                above = pose.copy()
                above[2, 3] = z
                targets.append(above)
            stacked = np.stack(targets)
            seeds = self.kin.turned_seeds(stacked, q0, clip=False)
            turnable = np.flatnonzero(self.kin.beyond_limits(seeds) <= QUICK_TURN_EXCESS)
            quick = (
                self.kin.solve(stacked[turnable], seeds[turnable], max_iter=QUICK_IK_ITERATIONS)
                if turnable.size
                else None
            )
            if quick is not None and quick.ok.any():
                self._above_z_used = z
                pending = np.setdiff1d(np.arange(len(low_poses)), turnable[quick.ok])

                def rest(pending=pending, stacked=stacked) -> list[tuple[int, np.ndarray]]:
                    sol = self.kin.solve(
                        stacked[pending], self.kin.turned_seeds(stacked[pending], q0)
                    )
                    return [(int(i), sol.q[k]) for k, i in enumerate(pending) if sol.ok[k]]

                found = [(int(i), quick.q[k]) for k, i in enumerate(turnable) if quick.ok[k]]
                return found, (rest if pending.size else None)
            sol = self.kin.solve_with_restarts(stacked, q0, rng_seed=_target_seed(xyz), turn=True)
            found = [(i, sol.q[i]) for i in range(len(low_poses)) if sol.ok[i]]
            if found:
                self._above_z_used = z
                return found, None
        self._above_z_used = heights[-1]
        return [], None

    def _pick_motion(self, obj, q0, vertical, half_open, suction) -> _Plan:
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
        variants = (
            [0.0, math.pi]
            if spec.shape not in ("sphere", "cylinder")
            else [k * math.pi / 2 for k in range(4)]
        )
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
        last: Rejected | None = None
        for obj_target, vertical in solved:
            try:
                plan = self._place_motion(obj, q0, vertical, obj_target, x, y)
            except Rejected as why:
                last = why
                self._restore_hold(q0, grip)
                continue
            self._film(plan)
            return f"placed {obj} at ({_fmt(x)}, {_fmt(y)})", plan.duration + GRIPPER_ACTUATION_S
        assert last is not None
        raise last

    def _restore_hold(self, q0: np.ndarray, grip: _Grip) -> None:
        self.scene.set_arm(q0)
        self.scene.set_fingers(
            MAX_HALF_OPENING if grip.suction else self.scene.task.object(grip.obj).width / 2
        )
        self.scene.held = grip.obj
        self.grip = grip
        self._carry()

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

    def _release_candidates(self, candidates, q0: np.ndarray):
        found = self._vertical_paths([tcp for _, tcp in candidates], q0, candidates[0][1][:3, 3])
        return found.map(lambda c: (candidates[c[0]][0], c[1]))

    def _place_motion(self, obj, q0, vertical, obj_target, x, y) -> _Plan:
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

    # -- animation ---------------------------------------------------------------------------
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

    # -- sweeping a segment ----------------------------------------------------------------------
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

    @staticmethod
    def _collision_message(hit: Collision, doing: str) -> str:
        return f"collision between {hit.mover} and {hit.obstacle} while {doing}"

    # -- frames ----------------------------------------------------------------------------------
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


def _target_seed(xyz: np.ndarray) -> int:
    """A restart seed derived from the target itself: the same action always restarts alike."""
    return (
        int.from_bytes(np.round(np.asarray(xyz, dtype=float), 6).tobytes()[:8], "little")
        & 0x7FFFFFFF
    )
