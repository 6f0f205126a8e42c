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

    def _rotations(self, q: np.ndarray) -> np.ndarray:
        """(B, n, 3, 3) rotations about each joint's axis (Rodrigues, as pytorch-kinematics)."""
        theta = q[:, self.joint_of]
        c, s = np.cos(theta), np.sin(theta)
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
        rot = self._rotations(q)
        T = np.broadcast_to(np.eye(4), (batch, 4, 4)).copy()
        z = np.empty((batch, self.n, 3))
        p = np.empty((batch, self.n, 3))
        joint = np.zeros((batch, 4, 4))
        joint[:, 3, 3] = 1.0
        for j in range(self.n):
            T = T @ self._pre[j]
            p[:, j] = T[:, :3, 3]
            z[:, j] = T[:, :3, :3] @ self._axes[j]
            joint[:, :3, :3] = rot[:, j]
            T = T @ joint
        T = T @ self.post
        jac = np.empty((batch, 6, self.n))
        jac[:, :3] = np.cross(z, T[:, None, :3, 3] - p).transpose(0, 2, 1)
        jac[:, 3:] = z.transpose(0, 2, 1)
        return T, jac

    def fk(self, q: np.ndarray) -> np.ndarray:
        return self.fk_jacobian(q)[0]
