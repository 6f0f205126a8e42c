"""The hand: what it holds and how (the grip), the held object carried rigidly with it, and the
poses of the TCP and of the objects as 4x4 matrices."""

from __future__ import annotations

import mujoco
import numpy as np

from vlmplan.motion.gripper import MAX_HALF_OPENING, RELEASE_OPENING
from vlmplan.motion.plans import Grip, mat_to_quat, pose_matrix
from vlmplan.tasks.scene import Scene, quat_to_mat


class Hand:
    """The gripper's hold on a scene's objects: ``grip`` is how the held object sits in the
    hand (``None`` with nothing held); ``scene.held`` names it."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.grip: Grip | None = None
        self.tcp_body = int(scene.model.site_bodyid[scene.tcp_site])  # the TCP's body
        # Views of the scene's arrays that ``carry`` reads and writes (the data is never
        # replaced): the TCP body's pose, and per object its position, orientation, velocity.
        self._tcp_pos = scene.data.xpos[self.tcp_body]
        self._tcp_quat = scene.data.xquat[self.tcp_body]
        self._free: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def tcp_pose(self) -> np.ndarray:
        """The TCP's pose at the current kinematics."""
        d = self.scene.data
        return pose_matrix(
            d.site_xpos[self.scene.tcp_site].copy(),
            d.site_xmat[self.scene.tcp_site].reshape(3, 3).copy(),
        )

    def object_pose(self, obj: str) -> np.ndarray:
        """The object's pose, from its free joint."""
        a = self.scene.obj_qadr[obj]
        q = self.scene.data.qpos
        return pose_matrix(q[a : a + 3].copy(), quat_to_mat(q[a + 3 : a + 7]))

    def set_object_pose(self, obj: str, pose: np.ndarray) -> None:
        self.scene.set_object_pose(obj, pose[:3, 3], mat_to_quat(pose[:3, :3]))

    def closed_opening(self, obj: str, suction: bool) -> float:
        """Each finger's opening while it holds ``obj`` (fully open for a suction grasp)."""
        return MAX_HALF_OPENING if suction else self.scene.task.object(obj).width / 2

    def grasp(self, obj: str, half_open: float, suction: bool) -> None:
        """Close the fingers on ``obj`` where the hand is now and hold it: its grip is its pose
        in the TCP frame (and in the TCP body's frame, for :meth:`carry`)."""
        scene = self.scene
        scene.set_fingers(self.closed_opening(obj, suction))
        mujoco.mj_kinematics(scene.model, scene.data)
        tcp = self.tcp_pose()
        obj_pose = self.object_pose(obj)
        d = scene.data
        a, body = scene.obj_qadr[obj], self.tcp_body
        body_pos, body_quat, inverse = np.empty(3), np.empty(4), np.empty(4)
        mujoco.mju_negQuat(inverse, d.xquat[body])
        mujoco.mju_rotVecQuat(body_pos, d.qpos[a : a + 3] - d.xpos[body], inverse)
        mujoco.mju_mulQuat(body_quat, inverse, d.qpos[a + 3 : a + 7])
        self.grip = Grip(
            obj, np.linalg.inv(tcp) @ obj_pose, half_open, suction, body_pos, body_quat
        )
        scene.held = obj

    def hold(self, grip: Grip) -> None:
        """Hold ``grip``'s object again as ``grip`` says, the fingers closed on it, the object
        moved with the hand as it is now."""
        self.scene.set_fingers(self.closed_opening(grip.obj, grip.suction))
        self.scene.held = grip.obj
        self.grip = grip
        self.carry()

    def let_go(self) -> None:
        """Let go of the held object (it becomes an obstacle): the fingers open beyond it."""
        grip = self.grip
        assert grip is not None
        scene = self.scene
        scene.held = None
        self.grip = None
        width = scene.task.object(grip.obj).width
        scene.set_fingers(
            MAX_HALF_OPENING if grip.suction else min(MAX_HALF_OPENING, width / 2 + RELEASE_OPENING)
        )

    def carry(self) -> None:
        """Move the held object rigidly with the hand (by the hand's pose from mj_kinematics)."""
        grip = self.grip
        assert grip is not None
        scene = self.scene
        mujoco.mj_kinematics(scene.model, scene.data)
        pos, quat, vel = self._free.get(grip.obj) or self._free_views(grip.obj)
        mujoco.mju_rotVecQuat(pos, grip.body_pos, self._tcp_quat)
        pos += self._tcp_pos
        mujoco.mju_mulQuat(quat, self._tcp_quat, grip.body_quat)
        vel[:] = 0.0

    def _free_views(self, obj: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Views of ``obj``'s free-joint position, orientation and velocity (for ``carry``)."""
        d, a, v = self.scene.data, self.scene.obj_qadr[obj], self.scene.obj_dadr[obj]
        views = self._free[obj] = (d.qpos[a : a + 3], d.qpos[a + 3 : a + 7], d.qvel[v : v + 6])
        return views
