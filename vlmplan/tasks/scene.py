"""The MuJoCo scene of a task: robosuite's table arena, Panda and objects in one model.

The model is compiled once per task and process; each :class:`Scene` owns its ``MjData``, so
reset, motion and rendering reuse it instead of rebuilding anything per trial or action.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import os
import sys
import threading
import types
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vlmplan.concurrency import once
from vlmplan.tasks import layout
from vlmplan.tasks.spec import ObjectSpec, Receptacle, TaskSpec
from vlmplan.user_cache import cache_home

if TYPE_CHECKING:
    import mujoco

log = logging.getLogger(__name__)

ROBOT_PREFIX = "robot0_"
GRIPPER_PREFIX = "gripper0_right_"
ARM_JOINTS = tuple(f"{ROBOT_PREFIX}joint{i}" for i in range(1, 8))
FINGER_JOINTS = (f"{GRIPPER_PREFIX}finger_joint1", f"{GRIPPER_PREFIX}finger_joint2")
TCP_SITE = f"{GRIPPER_PREFIX}grip_site"
# Each finger joint's range, open at home (the gripper's geometry is in vlmplan.motion.gripper).
FINGER_TRAVEL = 0.04
ROBOT_BASE_BODY = f"{ROBOT_PREFIX}base"
# Home: the arm folded back over its base, gripper down, out of the cameras' way.
HOME_QPOS = np.array([0.0, -1.2, 0.0, -3.0, 0.0, 1.8, 0.785])


def _quiet_robosuite() -> None:
    """robosuite warns at import about optional extras we do not use; keep errors only.

    It reads its settings from an optional ``robosuite.macros_private`` module; we provide one.
    """
    if "robosuite.macros_private" not in sys.modules:
        private = types.ModuleType("robosuite.macros_private")
        private.CONSOLE_LOGGING_LEVEL = "ERROR"  # type: ignore[attr-defined]
        private.FILE_LOGGING_LEVEL = None  # type: ignore[attr-defined]
        sys.modules["robosuite.macros_private"] = private


# Bumped when what a stored MJCF or model means changes. An MJCF's key also holds every source
# file of vlmplan, robosuite's and NumPy's versions and the task; a model's, MuJoCo's version,
# the MJCF and every file it names: a changed scene, asset or library builds them again.
SCENE_FORMAT = 1
KEEP_SCENES = 3  # the newest stored MJCFs and models per task: two checkouts in turn find theirs


@once
def scene_xml(task: TaskSpec) -> str:
    """The task's MJCF (once per process). Assembling it imports robosuite and builds the
    Panda, the arena and the objects' looks, about a second; the MJCF is kept in the user's
    cache folder (``scenes/``) under a key of everything that writes it, and read back by the
    next process while every file it names (the meshes, the looks' textures) is there."""
    path = cache_home() / "scenes" / f"{task.id}-{_scene_key(task)}.xml"
    with contextlib.suppress(OSError, UnicodeDecodeError):
        xml = path.read_text(encoding="utf-8")
        if all(Path(name).is_file() for name in named_files(xml)):
            return xml
    xml = assemble_xml(task)
    _keep(path, lambda tmp: tmp.write_text(xml, encoding="utf-8"))
    return xml


def _scene_key(task: TaskSpec) -> str:
    """A digest of the format, the code that writes the MJCF (:func:`_code_digest`) and the
    task."""
    import hashlib

    parts = f"{SCENE_FORMAT}|{_code_digest(Path(__file__))}|{task!r}"
    return hashlib.sha256(parts.encode()).hexdigest()[:24]


@once
def _code_digest(module_file: Path) -> str:
    """A digest of robosuite's and NumPy's versions and place and of the bytes of every ``.py``
    and ``.json`` file of the package ``module_file`` sits in (vlmplan): any change to the code
    makes it new. Read once per process, not once per task."""
    import hashlib
    from importlib.metadata import version
    from importlib.util import find_spec

    robosuite = find_spec("robosuite")
    origin = robosuite.origin if robosuite is not None else None
    digest = hashlib.sha256(f"{version('robosuite')}|{origin}|{np.__version__}|".encode())
    package = module_file.resolve().parents[1]
    for source in sorted(package.rglob("*")):
        if source.suffix in (".py", ".json") and source.is_file():
            digest.update(f"|{source.relative_to(package)}|".encode())
            digest.update(source.read_bytes())
    return digest.hexdigest()


def named_files(xml: str) -> list[str]:
    """The files an MJCF names (its meshes and textures), each once, sorted."""
    import re

    return sorted(set(re.findall(r'\bfile="([^"]+)"', xml)))


def assemble_xml(task: TaskSpec) -> str:
    """The task's MJCF, assembled from robosuite's models."""
    _quiet_robosuite()
    from robosuite.models.arenas import TableArena
    from robosuite.models.bases import robot_base_factory
    from robosuite.models.grippers import gripper_factory
    from robosuite.models.robots import Panda
    from robosuite.models.tasks import ManipulationTask
    from robosuite.utils.mjcf_utils import array_to_string, new_element

    from vlmplan.tasks.mjcf import object_model

    robot = Panda(idn=0)
    robot.add_base(robot_base_factory(robot.default_base, idn=0))
    robot.add_gripper(gripper_factory("PandaGripper", idn="0_right"), robot.eef_name["right"])
    robot.set_base_xpos(robot.base_xpos_offset["table"](layout.TABLE_FULL_SIZE[0]))

    arena = TableArena(
        table_full_size=layout.TABLE_FULL_SIZE, table_offset=(0, 0, layout.TABLE_TOP_Z)
    )
    arena.set_origin([0, 0, 0])
    for name, pos, xyaxes in _camera_poses():
        arena.worldbody.append(
            new_element(
                "camera",
                name=name,
                pos=array_to_string(pos),
                xyaxes=array_to_string(xyaxes),
                fovy="50",
            )
        )

    receptacles = []
    for rec in task.receptacles:
        model = rec.model()
        body = model.get_obj()
        body.set(
            "pos",
            array_to_string(
                (rec.center[0], rec.center[1], layout.TABLE_TOP_Z + rec.rim_height / 2)
            ),
        )
        receptacles.append(model)
    objects = [object_model(obj) for obj in task.objects]

    world = ManipulationTask(
        mujoco_arena=arena, mujoco_robots=[robot], mujoco_objects=receptacles + objects
    )
    option = world.root.find("option")
    if option is not None:
        option.set("timestep", "0.002")
    return world.get_xml()


def _camera_poses() -> list[tuple[str, tuple[float, float, float], tuple[float, ...]]]:
    look_at = np.array([-0.22, 0.0, layout.TABLE_TOP_Z])
    tilt = np.deg2rad(42.0)
    back = np.array([np.cos(tilt), 0.0, np.sin(tilt)])
    front_pos = look_at + 1.2 * back
    front_axes = (0.0, 1.0, 0.0, -np.sin(tilt), 0.0, np.cos(tilt))
    top_pos = (-0.16, 0.0, layout.TABLE_TOP_Z + 1.0)
    top_axes = (0.0, -1.0, 0.0, 1.0, 0.0, 0.0)
    return [("front", tuple(front_pos), front_axes), ("top", top_pos, top_axes)]


@once
def compiled_model(task: TaskSpec) -> mujoco.MjModel:
    """The task's compiled model (once per process). Compiling decodes the arena's and the
    objects' textures and the robot's meshes, 1.3 s; the compiled model is kept in the user's
    cache folder (``models/``) as MuJoCo's own binary file, the same model byte for byte, which
    the next process reads in 0.13 s."""
    return load_or_compile(scene_xml(task), task.id)


def load_or_compile(xml: str, name: str) -> mujoco.MjModel:
    """The model of ``xml``: read from the cache where this MJCF, the files it names and this
    MuJoCo were compiled before, else compiled (and stored, unless the cache cannot be
    written)."""
    import mujoco

    key = _model_key(xml)
    path = cache_home() / "models" / f"{name}-{key}.mjb" if key else None
    if path is not None and path.is_file():
        try:
            return mujoco.MjModel.from_binary_path(str(path))
        except ValueError as err:  # unreadable: compiled again, and the file replaced
            log.warning("compiled model %s unreadable (%s): compiling the scene again", path, err)
    model = mujoco.MjModel.from_xml_string(xml)
    if path is not None:
        _keep(path, lambda tmp: mujoco.mj_saveModel(model, str(tmp), None))
    return model


def _model_key(xml: str) -> str | None:
    """A digest of the format, MuJoCo's version, the MJCF and the contents of every file it
    names; none when a named file cannot be read (then the model is not stored)."""
    import hashlib

    import mujoco

    digest = hashlib.sha256(f"{SCENE_FORMAT}|{mujoco.__version__}|".encode())
    digest.update(xml.encode("utf-8"))
    for name in named_files(xml):
        try:
            data = Path(name).read_bytes()
        except OSError:
            return None
        digest.update(f"|{name}|{len(data)}|".encode())
        digest.update(data)
    return digest.hexdigest()[:24]


def _keep(path: Path, write: Callable[[Path], object]) -> None:
    """Write ``path`` with ``write(tmp)`` (whole, then renamed: a reader never sees part of
    one), and keep the newest :data:`KEEP_SCENES` files of its task and kind."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write(tmp)
        os.replace(tmp, path)
    except OSError as err:  # a read-only or full home: every process builds its own
        log.debug("not kept at %s: %s", path, err)
        with contextlib.suppress(OSError):
            tmp.unlink()
        return
    with contextlib.suppress(OSError):  # another process may be pruning them too
        task = path.name.rsplit("-", 1)[0]
        older = sorted(
            path.parent.glob(f"{task}-*{path.suffix}"), key=lambda p: p.stat().st_mtime_ns
        )
        for stale in older[:-KEEP_SCENES]:
            stale.unlink(missing_ok=True)


@dataclass(frozen=True)
class SceneState:
    """A frozen copy of a live scene: what a planner may read, and simulate from (see
    ``vlmplan.motion.sandbox``). ``grip`` is the motion stack's hold on ``held``, opaque here."""

    task_id: str
    qpos: np.ndarray
    qvel: np.ndarray
    held: str | None
    grip: object | None
    release_checks: bool

    def state_bytes(self) -> bytes:
        """The same bytes as the live scene's :meth:`Scene.state_bytes`."""
        return self.qpos.tobytes() + (self.held or "").encode()


@dataclass(frozen=True)
class ObjectPose:
    """An object's pose as the rest of the code uses it: position and yaw (and full quat)."""

    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]  # w, x, y, z

    @property
    def yaw(self) -> float:
        w, x, y, z = self.quat
        return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))

    @property
    def tilt(self) -> float:
        """Angle between the object's z axis and the world's z axis."""
        w, x, y, z = self.quat
        zz = 1 - 2 * (x * x + y * y)
        return float(np.arccos(np.clip(zz, -1.0, 1.0)))


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    w, x, y, z = quat
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """Indices as a slice where they are contiguous (cheaper to read and write arrays with)."""
    start = int(idx[0])
    return (
        slice(start, start + len(idx)) if np.array_equal(idx, start + np.arange(len(idx))) else idx
    )


# The model fields a scene's collision checks switch (vlmplan.motion.collision) and set back;
# a copy taken from the pool gets them from the compiled model again, whatever its last user did.
SWITCHED_FIELDS = (
    "geom_contype",
    "geom_conaffinity",
    "geom_margin",
    "body_contype",
    "body_conaffinity",
    "body_margin",
)


class ModelCopies:
    """Copies of a task's compiled model that no scene uses, for the next scene of the task.

    A scene needs a copy of its own (collision checks switch contact bits on it, so scenes in
    parallel threads must not share one). Making one is a fresh 60 MB allocation, 80 ms on two
    cores; a sweep's process runs its jobs of one task one after another with a scene per
    trial thread, so a closed scene's copy is kept for the next. Only the copies of the task
    last asked for are kept: asking for another task's lets them go, so a process holds no
    more copies than it had scenes at once."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._source: mujoco.MjModel | None = None
        self._free: list[mujoco.MjModel] = []
        self.made = 0  # copies made (not taken from the pool), for the tests

    def take(self, task: TaskSpec) -> mujoco.MjModel:
        """A copy of ``task``'s compiled model that is the scene's alone, equal to it."""
        source = compiled_model(task)
        with self._lock:
            if self._source is not source:
                self._source, self._free = source, []
            model = self._free.pop() if self._free else None
            if model is None:
                self.made += 1
        if model is None:
            return copy.deepcopy(source)
        for name in SWITCHED_FIELDS:
            getattr(model, name)[:] = getattr(source, name)
        return model

    def give(self, task: TaskSpec, model: mujoco.MjModel) -> None:
        """``model``, taken for ``task`` and used by no scene any more, back to the pool (kept
        only while ``task``'s are the ones asked for)."""
        with self._lock:
            if self._source is compiled_model(task):
                self._free.append(model)

    def clear(self) -> None:
        with self._lock:
            self._source, self._free = None, []


MODEL_COPIES = ModelCopies()


class Scene:
    """A task's live MuJoCo state: object poses, the arm, and who holds what."""

    def __init__(self, task: TaskSpec) -> None:
        import mujoco

        self.task = task
        # A scene's own copy of the compiled model (see ModelCopies), given back by close().
        self.model = MODEL_COPIES.take(task)
        self.data = mujoco.MjData(self.model)
        self.held: str | None = None
        m = self.model
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        self.arm_qadr = np.array([m.jnt_qposadr[jid(n)] for n in ARM_JOINTS])
        self.arm_dadr = np.array([m.jnt_dofadr[jid(n)] for n in ARM_JOINTS])
        # Slices where the addresses are contiguous (they are for the Panda): cheaper to set.
        self._arm_q, self._arm_v = as_slice(self.arm_qadr), as_slice(self.arm_dadr)
        self.finger_qadr = np.array([m.jnt_qposadr[jid(n)] for n in FINGER_JOINTS])
        self.finger_dadr = np.array([m.jnt_dofadr[jid(n)] for n in FINGER_JOINTS])
        self.obj_qadr = {o.name: int(m.jnt_qposadr[jid(f"{o.name}_joint0")]) for o in task.objects}
        self.obj_dadr = {o.name: int(m.jnt_dofadr[jid(f"{o.name}_joint0")]) for o in task.objects}
        self.obj_body = {
            o.name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{o.name}_root")
            for o in task.objects
        }
        self.tcp_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE)

    def close(self) -> None:
        """Give the scene's model copy back for the next scene of the task: the scene is not
        used after this (its model and data are gone)."""
        model = self.__dict__.pop("model", None)
        self.__dict__.pop("data", None)
        if model is not None:
            MODEL_COPIES.give(self.task, model)

    # -- state -------------------------------------------------------------------------------
    def reset(self, object_poses: dict[str, tuple[float, float, float, float]]) -> None:
        """Put the arm home and each object at (x, y, z, yaw), then recompute derived state."""
        import mujoco

        mujoco.mj_resetData(self.model, self.data)
        self.held = None
        self.set_arm(HOME_QPOS)
        self.set_fingers(FINGER_TRAVEL)
        for name, (x, y, z, yaw) in object_poses.items():
            self.set_object_pose(name, np.array([x, y, z]), yaw_quat(yaw))
        mujoco.mj_forward(self.model, self.data)

    def set_arm(self, q: np.ndarray) -> None:
        self.data.qpos[self._arm_q] = q
        self.data.qvel[self._arm_v] = 0.0

    def arm_q(self) -> np.ndarray:
        return self.data.qpos[self.arm_qadr].copy()

    def set_fingers(self, half_opening: float) -> None:
        """Each finger's travel from the centre, in metres (0 closed, FINGER_TRAVEL fully open)."""
        h = float(np.clip(half_opening, 0.0, FINGER_TRAVEL))
        self.data.qpos[self.finger_qadr] = (h, -h)
        self.data.qvel[self.finger_dadr] = 0.0

    def set_object_pose(self, name: str, pos: np.ndarray, quat: np.ndarray) -> None:
        a = self.obj_qadr[name]
        self.data.qpos[a : a + 3] = pos
        self.data.qpos[a + 3 : a + 7] = quat
        d = self.obj_dadr[name]
        self.data.qvel[d : d + 6] = 0.0

    def object_pose(self, name: str) -> ObjectPose:
        a = self.obj_qadr[name]
        q = self.data.qpos
        x, y, z, qw, qx, qy, qz = (float(v) for v in q[a : a + 7])
        return ObjectPose((x, y, z), (qw, qx, qy, qz))

    def object_world_points(self, name: str) -> np.ndarray:
        """The object's conservative hull points in the world frame, from the MuJoCo state."""
        a = self.obj_qadr[name]
        pos, quat = self.data.qpos[a : a + 3], self.data.qpos[a + 3 : a + 7]
        return self.task.object(name).hull_points() @ quat_to_mat(quat).T + pos

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, str | None]:
        return self.data.qpos.copy(), self.data.qvel.copy(), self.held

    def restore(self, snap: tuple[np.ndarray, np.ndarray, str | None]) -> None:
        import mujoco

        qpos, qvel, held = snap
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        self.data.qacc_warmstart[:] = 0.0
        self.held = held
        mujoco.mj_forward(self.model, self.data)

    def state_bytes(self) -> bytes:
        """The full configuration, for bit-for-bit comparisons."""
        return self.data.qpos.tobytes() + (self.held or "").encode()

    # -- receptacles -------------------------------------------------------------------------
    def receptacle_of(self, name: str) -> str | None:
        """The receptacle the object rests fully inside, if any (footprint within the inner boundary)."""
        if self.held == name:
            return None
        pts = self.object_world_points(name)
        bottom = float(pts[:, 2].min())
        for rec in self.task.receptacles:
            if (
                rec_contains(rec, pts[:, :2])
                and bottom <= layout.TABLE_TOP_Z + rec.rim_height + 0.05
            ):
                return rec.name
        return None

    def logical_receptacle_of_point(self, xy: tuple[float, float]) -> str | None:
        """The receptacle whose inner boundary contains a point (how a planned place is read)."""
        for rec in self.task.receptacles:
            if bool(rec.contains_xy(np.asarray(xy))):
                return rec.name
        return None


def rec_contains(rec: Receptacle, footprint_xy: np.ndarray) -> bool:
    return bool(np.all(rec.contains_xy(footprint_xy)))


def footprint(spec: ObjectSpec, x: float, y: float, yaw: float) -> np.ndarray:
    """The upright object's footprint points at (x, y, yaw), for planning and sampling."""
    pts = spec.outline_xy()
    c, s = np.cos(yaw), np.sin(yaw)
    return pts @ np.array([[c, s], [-s, c]]) + np.array([x, y])
