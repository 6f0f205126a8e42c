"""The Panda chain of pytorch-kinematics, evaluated in NumPy.

pytorch-kinematics builds the chain from the scene's MJCF (frames, fixed offsets, joint axes);
IK then evaluates forward kinematics and the geometric Jacobian tens of thousands of times on
batches of a few poses, where torch's per-call overhead dominates. This evaluates the same
chain, the same way, in NumPy (about 4x faster per call); tests check it against the chain.
"""

from __future__ import annotations

import numpy as np


class NumpyChain:
    """Forward kinematics and geometric Jacobian of a serial pytorch-kinematics chain."""

    def __init__(self, chain) -> None:
        offsets = chain._static_offsets.detach().cpu().numpy().astype(np.float64)
        types = chain.joint_type_indices.cpu().numpy()
        joints = chain._joint_indices_clamped.cpu().numpy()
        parents = chain._direct_parent_idx.cpu().numpy()
        if not np.array_equal(parents, np.arange(len(parents)) - 1):
            raise ValueError("not a serial chain")
        if np.any(types == 2):
            raise ValueError("prismatic joints are not supported")
        eef = int(chain._serial_eef_frame_idx)
        # Fold the fixed frames into the offsets before each revolute joint and after the last.
        self.pre: list[np.ndarray] = []  # offset before joint j's rotation
        self.axes: list[np.ndarray] = []
        self.joint_of: list[int] = []
        acc = np.eye(4)
        for frame in range(eef + 1):
            acc = acc @ offsets[frame]
            if types[frame] == 1:
                self.pre.append(acc)
                self.axes.append(
                    chain.axes[joints[frame]].detach().cpu().numpy().astype(np.float64)
                )
                self.joint_of.append(int(joints[frame]))
                acc = np.eye(4)
        self.post = acc
        self.n = len(self.pre)
        self._pre = np.stack(self.pre)
        self._axes = np.stack(self.axes)
        self._z_axes = bool(np.all(self._axes == (0.0, 0.0, 1.0)))
        # Per joint: the fixed offset's translation, and its rotation folded into the joint's
        # (R_j = R_pre_j @ rot(axis_j, q_j)); the axis as seen before the offset's rotation.
        self._pre_t = self._pre[:, :3, 3].copy()
        self._pre_r = self._pre[:, :3, :3].copy()
        self._pre_axes = np.einsum("jik,jk->ji", self._pre_r, self._axes)
        self._post_r = self.post[:3, :3].copy()
        self._post_t = self.post[:3, 3].copy()

    def _rotations(self, q: np.ndarray) -> np.ndarray:
        """(B, n, 3, 3) rotations about each joint's axis (Rodrigues, as pytorch-kinematics)."""
        theta = q[:, self.joint_of]
        c, s = np.cos(theta), np.sin(theta)
        if self._z_axes:  # every axis is +z (the Panda): the same numbers, fewer operations
            rot = np.zeros((*theta.shape, 3, 3))
            rot[..., 0, 0] = c
            rot[..., 0, 1] = -s
            rot[..., 1, 0] = s
            rot[..., 1, 1] = c
            rot[..., 2, 2] = 1.0
            return rot
        omc = 1.0 - c
        kx, ky, kz = self._axes[:, 0], self._axes[:, 1], self._axes[:, 2]
        rot = np.empty((*theta.shape, 3, 3))
        rot[..., 0, 0] = c + kx * kx * omc
        rot[..., 0, 1] = kx * ky * omc - kz * s
        rot[..., 0, 2] = kx * kz * omc + ky * s
        rot[..., 1, 0] = ky * kx * omc + kz * s
        rot[..., 1, 1] = c + ky * ky * omc
        rot[..., 1, 2] = ky * kz * omc - kx * s
        rot[..., 2, 0] = kz * kx * omc - ky * s
        rot[..., 2, 1] = kz * ky * omc + kx * s
        rot[..., 2, 2] = c + kz * kz * omc
        return rot

    def fk_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The end frame's poses (B, 4, 4) and geometric Jacobians (B, 6, n) in the base frame."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        batch = q.shape[0]
        joint_rot = self._pre_r @ self._rotations(q)  # (B, n, 3, 3)
        rot = np.empty((self.n + 1, batch, 3, 3))
        rot[0] = np.eye(3)
        pos = np.zeros((self.n + 1, batch, 3))
        z = np.empty((self.n, batch, 3))
        for j in range(self.n):
            # Joint j sits at the previous frame moved by its offset; it turns about its axis.
            np.matmul(rot[j], self._pre_t[j], out=pos[j + 1])
            pos[j + 1] += pos[j]
            np.matmul(rot[j], self._pre_axes[j], out=z[j])
            np.matmul(rot[j], joint_rot[:, j], out=rot[j + 1])
        end_rot = rot[-1] @ self._post_r
        end_pos = rot[-1] @ self._post_t + pos[-1]
        pose = np.zeros((batch, 4, 4))
        pose[:, :3, :3] = end_rot
        pose[:, :3, 3] = end_pos
        pose[:, 3, 3] = 1.0
        jac = np.empty((batch, 6, self.n))
        r = end_pos[None] - pos[1:]  # (n, B, 3): from each joint to the end
        jac[:, 0] = (z[..., 1] * r[..., 2] - z[..., 2] * r[..., 1]).T
        jac[:, 1] = (z[..., 2] * r[..., 0] - z[..., 0] * r[..., 2]).T
        jac[:, 2] = (z[..., 0] * r[..., 1] - z[..., 1] * r[..., 0]).T
        jac[:, 3:] = z.transpose(1, 2, 0)
        return pose, jac

    def fk(self, q: np.ndarray) -> np.ndarray:
        return self.fk_jacobian(q)[0]
