"""How far the movers can move: bounds on the speed, acceleration and travel of any point of
a moving geom along a joint-space line, which let a sweep advance as far as its clearance
allows (``docs/motion.md``)."""

from __future__ import annotations

import mujoco
import numpy as np

from vlmplan.tasks.scene import Scene


def reach_bounds(m: mujoco.MjModel, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each arm joint, bounds valid in every configuration, by the triangle inequality
    along the chain: (joints, bodies) from its anchor to each body's origin it moves, and
    (joints, geoms) to any point of each geom (plus the geom's offset and bounding radius)."""
    body_reach = np.zeros((len(joints), m.nbody))
    for i, j in enumerate(joints):
        b0 = int(m.jnt_bodyid[j])
        for b in range(m.nbody):
            path, k = [], b
            while k > 0 and k != b0:
                path.append(k)
                k = int(m.body_parentid[k])
            if k != b0:
                continue
            r = float(np.linalg.norm(m.jnt_pos[j]))
            for k in path:
                r += float(np.linalg.norm(m.body_pos[k]))
                for jj in range(m.body_jntadr[k], m.body_jntadr[k] + m.body_jntnum[k]):
                    r += 2.0 * float(np.linalg.norm(m.jnt_pos[jj]))
            body_reach[i, b] = r
    geom_reach = body_reach[:, m.geom_bodyid] + np.linalg.norm(m.geom_pos, axis=1) + m.geom_rbound
    return body_reach, geom_reach


class MoverBounds:
    """How far the movers of a collision check can move along a joint-space line: bounds on
    the speed, acceleration and travel of any of their points. The
    :class:`~vlmplan.motion.collision.CollisionWorld` holds one and sets its movers with each
    check mode."""

    def __init__(self, scene: Scene, joint_rows: slice | np.ndarray, joints: int) -> None:
        self.scene = scene
        self.joint_rows = joint_rows  # the arm joints' rows in MuJoCo's arrays
        self.moving = np.zeros(0, dtype=int)
        self.deepest = np.zeros(0, dtype=int)
        self.moving_rbound = np.zeros(0)
        self.reach = np.zeros(joints)

    def set_movers(
        self, moving: np.ndarray, deepest: np.ndarray, moving_rbound: np.ndarray, reach: np.ndarray
    ) -> None:
        """The moving geoms, the last arm joint that moves each, their bounding radii, and r_i:
        how far any point arm joint i moves can be from its anchor."""
        self.moving = moving
        self.deepest = deepest
        self.moving_rbound = moving_rbound
        self.reach = reach

    def speed(self, dq: np.ndarray) -> float:
        """The fastest any point of a moving geom moves per unit of f when the arm moves along
        the joint-space line q + f dq, at the current kinematics.

        A point p on a geom moved by joints 1..k moves at p' = sum_i dq_i w_i x (p - a_i) (w_i
        joint i's axis, a_i its anchor): at the geom's centre c this is exact, and p is within
        the geom's bounding radius rho of c, so |p'| <= |c'| + rho |sum_i dq_i w_i|."""
        d = self.scene.data
        n = len(self.moving)
        # Coordinates first, (3, geoms + joints): each operation runs along geoms and joints;
        # the geoms' omega x c and the joints' w_i x a_i in one cross product.
        w = (d.xaxis[self.joint_rows] * dq[:, None]).T
        # Joints 1..k move a geom: prefix sums give its angular velocity and sum_i w_i x a_i.
        omega = w.cumsum(1).take(self.deepest, axis=1)
        points = np.concatenate(
            (d.geom_xpos.take(self.moving, axis=0).T, d.xanchor[self.joint_rows].T), axis=1
        )
        moved = _cross(np.concatenate((omega, w), axis=1), points)
        v_centre = moved[:, :n]
        v_centre -= moved[:, n:].cumsum(1).take(self.deepest, axis=1)
        return float((_norms(v_centre) + self.moving_rbound * _norms(omega)).max(initial=0.0))

    def accel(self, dq: np.ndarray) -> float:
        """A bound, valid in every configuration, on the acceleration per unit of f squared of
        any point p of a moving geom along q + f dq. Differentiating p' once more, joint i's
        axis turns with its parent (at most S_i = sum_{j<i} |dq_j|) and p moves relative to
        a_i at most S_i r_i + sum_{j>=i} |dq_j| r_j, so
        |p''| <= sum_i |dq_i| (2 S_i r_i + sum_{j>=i} |dq_j| r_j), with r_i >= |p - a_i| for
        every point joint i moves (``docs/motion.md``)."""
        adq = np.abs(dq)
        prefix = np.cumsum(adq)
        moment = adq * self.reach
        return float(2.0 * np.dot(moment, prefix - adq) + np.dot(moment, prefix))

    def travel(self, dq: np.ndarray) -> float:
        """A bound, valid in every configuration, on how far any point of a moving geom moves
        per unit of f along q + f dq: sum_i |dq_i| r_i."""
        return float(np.abs(dq) @ self.reach)


def _norms(v: np.ndarray) -> np.ndarray:
    """The lengths of the columns of a (3, n) array."""
    sq = v * v
    out = sq[0] + sq[1]
    out += sq[2]
    return np.sqrt(out, out=out)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Column-wise cross products of (3, n) arrays, in five NumPy operations (``np.cross``
    costs more on small arrays): rows 1, 2, 0 and 2, 0, 1 are views of each array extended
    by its first two rows."""
    a2, b2 = np.concatenate((a, a[:2])), np.concatenate((b, b[:2]))
    out = a2[1:4] * b2[2:5]
    out -= a2[2:5] * b2[1:4]
    return out
