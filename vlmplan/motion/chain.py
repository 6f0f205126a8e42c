"""The Panda chain of pytorch-kinematics, evaluated in NumPy.

pytorch-kinematics builds the chain from the scene's MJCF (frames, fixed offsets, joint axes);
IK then evaluates forward kinematics and the geometric Jacobian tens of thousands of times on
batches of a few poses, where torch's per-call overhead dominates. This evaluates the same
chain, the same way, in NumPy (about 4x faster per call); tests check it against the chain.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class NumpyChain:
    """Forward kinematics and geometric Jacobian of a serial pytorch-kinematics chain."""

    def __init__(self, pre: np.ndarray, axes: np.ndarray, joint_of: np.ndarray, post: np.ndarray):
        """``pre[j]``: the fixed offset before joint ``j``'s rotation about ``axes[j]`` (joint
        ``joint_of[j]`` of q); ``post``: the offset after the last (see :meth:`of_chain`)."""
        self.pre = list(pre)
        self.axes = list(axes)
        self.joint_of = [int(j) for j in joint_of]
        self.post = np.asarray(post, dtype=np.float64)
        self.n = len(self.pre)
        self._pre = np.stack(self.pre).astype(np.float64)
        self._axes = np.stack(self.axes).astype(np.float64)
        self._z_axes = bool(np.all(self._axes == (0.0, 0.0, 1.0)))
        # Per joint: the fixed offset's translation, and its rotation folded into the joint's
        # (R_j = R_pre_j @ rot(axis_j, q_j)).
        self._pre_t = self._pre[:, :3, 3].copy()
        self._pre_r = self._pre[:, :3, :3].copy()
        self._signed_terms = _signed_terms(self._pre_r) if self._z_axes else None

    def _joint_rotations(self, q: np.ndarray) -> np.ndarray:
        """(B, n, 3, 3): R_pre_j @ rot(axis_j, q_j) for every joint.

        Where every axis is +z and every R_pre_j a signed permutation (entries exactly 0 and
        +-1, as the Panda's), entry (i, k) of the product is exactly a c_j + b s_j + e with a,
        b, e in {0, +-1}, one of them non-zero: the matrix product's single non-zero product,
        exact, plus exact zeros (at most one of a, b, e is non-zero); where all are zero, +0, as
        the product's sum from +0 gives (bit for bit the same on random and home poses).
        So the same numbers in three NumPy operations, not a 3x3 product per joint and pose."""
        if self._signed_terms is None:
            return self._pre_r @ self._rotations(q)
        a, b, e = self._signed_terms
        theta = q[:, self.joint_of, None, None]
        out = np.cos(theta) * a
        out += np.sin(theta) * b
        out += e
        return out

    @classmethod
    def of_chain(cls, chain: Any) -> NumpyChain:
        """The arrays of a ``pytorch_kinematics.SerialChain``."""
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
        pre, axes, joint_of = [], [], []
        acc = np.eye(4)
        for frame in range(eef + 1):
            acc = acc @ offsets[frame]
            if types[frame] == 1:
                pre.append(acc)
                axes.append(chain.axes[joints[frame]].detach().cpu().numpy().astype(np.float64))
                joint_of.append(int(joints[frame]))
                acc = np.eye(4)
        return cls(np.stack(pre), np.stack(axes), np.asarray(joint_of), acc)

    def arrays(self) -> dict[str, np.ndarray]:
        """What :meth:`__init__` takes, to store (``np.savez``) and build again bit for bit."""
        return {
            "pre": self._pre,
            "axes": self._axes,
            "joint_of": np.asarray(self.joint_of),
            "post": self.post,
        }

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
        batch, n = q.shape[0], self.n
        # Each joint's transform from the previous joint's frame: its fixed offset, then its
        # rotation. Their running products are the frames after each joint (n, B, 4, 4); a
        # frame's origin is its joint's anchor, and its rotation carries the joint's axis.
        local = np.empty((batch, n, 4, 4))
        local[..., :3, :3] = self._joint_rotations(q)
        local[..., :3, 3] = self._pre_t
        local[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
        frames = np.empty((n, batch, 4, 4))
        frames[0] = local[:, 0]
        for j in range(1, n):
            np.matmul(frames[j - 1], local[:, j], out=frames[j])
        pose = frames[-1] @ self.post
        rot = frames[:, :, :3, :3]
        z = rot[..., 2] if self._z_axes else (rot @ self._axes[:, None, :, None])[..., 0]
        r = pose[None, :, :3, 3] - frames[:, :, :3, 3]  # (n, B, 3): from each joint to the end
        jac = np.empty((batch, 6, n))
        jac[:, 0] = (z[..., 1] * r[..., 2] - z[..., 2] * r[..., 1]).T
        jac[:, 1] = (z[..., 2] * r[..., 0] - z[..., 0] * r[..., 2]).T
        jac[:, 2] = (z[..., 0] * r[..., 1] - z[..., 1] * r[..., 0]).T
        jac[:, 3:] = z.transpose(1, 2, 0)
        return pose, jac

    def fk(self, q: np.ndarray) -> np.ndarray:
        return self.fk_jacobian(q)[0]


def _signed_terms(pre_r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """For rotations ``pre_r`` (n, 3, 3) that are signed permutations (exactly 0 and +-1):
    the coefficients a, b, e (n, 3, 3) with pre_r @ rot_z(q) = a cos q + b sin q + e, where
    each entry has one non-zero coefficient (``NumpyChain._joint_rotations``); else None."""
    exact = np.isin(pre_r, (0.0, 1.0, -1.0)).all()
    ones = np.abs(pre_r)
    if not (exact and (ones.sum(axis=1) == 1).all() and (ones.sum(axis=2) == 1).all()):
        return None
    # rot_z(q) = cos q C + sin q S + Z, with C, S, Z these constant matrices.
    c_part = np.diag([1.0, 1.0, 0.0])
    s_part = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    z_part = np.diag([0.0, 0.0, 1.0])
    # Signed permutations times 0/+-1 matrices: exact; +0.0 turns -0 into +0.
    return tuple(pre_r @ part + 0.0 for part in (c_part, s_part, z_part))  # type: ignore[return-value]
