"""Collision checks in MuJoCo: the arm, the gripper and a held object against everything else.

For checking, geoms are split into *movers* (the robot and the held object) and *obstacles*
(table, floor, receptacles and the other objects) through MuJoCo's contype/conaffinity bits, so
``mj_collision`` only reports mover-obstacle pairs; physics (settling a released object) puts
the model's own bits back.

Sweeps advance conservatively: ``probe`` reads a lower bound on the movers' clearance (the
movers' world-aligned boxes against the obstacles', then MuJoCo's contacts within a margin),
and ``speed``, ``accel`` and ``travel`` bound how far any point of the movers moves along a
joint-space line (``bounds.MoverBounds``), so that a check may come as far on as the clearance
allows (``docs/motion.md``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import mujoco
import numpy as np

from vlmplan.motion.bounds import MoverBounds, reach_bounds
from vlmplan.tasks.scene import Scene, as_slice

PENETRATION_TOL = 0.002  # m: resting contacts and grazes shallower than this are not collisions
FINGER_BODIES = (
    "gripper0_right_leftfinger",
    "gripper0_right_rightfinger",
    "gripper0_right_finger_joint1_tip",
    "gripper0_right_finger_joint2_tip",
)


@dataclass(frozen=True)
class _Mode:
    """The contact settings and geom sets of one check mode (``CollisionWorld.check_mode``)."""

    contype: np.ndarray
    conaffinity: np.ndarray
    margin: np.ndarray
    bodies: tuple[np.ndarray, np.ndarray, np.ndarray]
    is_mover: np.ndarray
    moving: np.ndarray
    moving_by: np.ndarray
    moving_rbound: np.ndarray
    deepest: np.ndarray
    reach: np.ndarray
    held_geoms: np.ndarray
    obstacles: np.ndarray
    box_offset: np.ndarray
    moving_aabb: np.ndarray
    obstacle_aabb: np.ndarray
    gap: np.ndarray


@dataclass(frozen=True)
class Collision:
    mover: str  # "the gripper", "the arm" or the held object's name
    obstacle: str  # "the table", "the basket", an object's name
    depth: float


class CollisionWorld:
    """A scene's geoms as movers and obstacles, the check modes that collide only the pairs of
    one with the other, and the probes of a check; ``bounds`` bounds how far the movers of the
    current check mode can move."""

    def __init__(self, scene: Scene) -> None:
        m = scene.model
        self.scene = scene
        self.physics_contype = m.geom_contype.copy()
        self.physics_conaffinity = m.geom_conaffinity.copy()
        collidable = (self.physics_contype != 0) | (self.physics_conaffinity != 0)
        body_names = [m.body(int(b)).name for b in m.geom_bodyid]
        self.geom_label, self.robot_geoms, self.finger_geoms = _geom_labels(scene, body_names)
        object_of = {f"{o.name}_root": o.name for o in scene.task.objects}
        self.object_geoms: dict[str, np.ndarray] = {
            obj.name: np.array([object_of.get(b) == obj.name for b in body_names])
            for obj in scene.task.objects
        }
        self.collidable = collidable
        self.physics_margin = m.geom_margin.copy()
        self.physics_body = (
            m.body_contype.copy(),
            m.body_conaffinity.copy(),
            m.body_margin.copy(),
        )
        self.arm_joints = np.array([m.joint(f"robot0_joint{i}").id for i in range(1, 8)])
        joint_rows = as_slice(self.arm_joints)  # the joints' rows in MuJoCo's arrays
        # Which collidable robot geoms each arm joint moves (the base and the mount never move).
        self.moved_by = _moved_by(m, self.arm_joints) & collidable & self.robot_geoms
        self._is_box = m.geom_type == mujoco.mjtGeom.mjGEOM_BOX
        self._is_mover = np.zeros(m.ngeom, dtype=bool)
        self.margin = 0.0
        self._moving = np.zeros(0, dtype=int)
        self._moving_by = np.zeros((len(self.arm_joints), 0), dtype=bool)
        self.bounds = MoverBounds(scene, joint_rows, len(self.arm_joints))
        self._modes: dict[tuple[str | None, str | None, float], _Mode] = {}
        self._settle: dict[frozenset[str], tuple] = {}
        self._boxes: dict[tuple[bytes, bytes, bytes], tuple[np.ndarray, np.ndarray]] = {}
        self._body_reach, self._chain_reach = reach_bounds(m, self.arm_joints)

    def check_mode(self, held: str | None, allowed: str | None = None, margin: float = 0.0) -> None:
        """Set the contact bits so that ``mj_collision`` reports only mover-obstacle pairs:
        movers have contype 0 and conaffinity 1|2, obstacles contype 1 and conaffinity 0. The
        ``allowed`` object's geoms get contype 2 and the fingers conaffinity 1, so the fingers'
        pairs with it (they may touch it) are not even collided. The moving geoms get contact
        ``margin`` (see ``probe``). Needs the current kinematics (with the held object)."""
        m, d = self.scene.model, self.scene.data
        mode = self._modes.get((held, allowed, margin))
        if mode is None:
            mode = self._modes[(held, allowed, margin)] = self._mode(held, allowed, margin)
        m.geom_contype[:] = mode.contype
        m.geom_conaffinity[:] = mode.conaffinity
        m.geom_margin[:] = mode.margin
        m.body_contype[:], m.body_conaffinity[:], m.body_margin[:] = mode.bodies
        self.margin = margin
        self._is_mover, self._moving, self._moving_by = mode.is_mover, mode.moving, mode.moving_by
        self._box_offset = mode.box_offset
        self._moving_aabb = mode.moving_aabb
        reach = mode.reach
        if held is not None:
            # The held object is rigid with the hand: as far from the hand as it is now.
            hand = int(m.site_bodyid[self.scene.tcp_site])
            off = np.linalg.norm(d.geom_xpos[mode.held_geoms] - d.xpos[hand], axis=1)
            held_reach = self._body_reach[:, hand, None] + off + m.geom_rbound[mode.held_geoms]
            reach = np.maximum(mode.reach, held_reach.max(axis=1, initial=0.0))
        self.bounds.set_movers(mode.moving, mode.deepest, mode.moving_rbound, reach)
        self._obstacle_centre, self._obstacle_half = self._obstacle_boxes(mode)
        self._gap = mode.gap

    def _obstacle_boxes(self, mode: _Mode) -> tuple[np.ndarray, np.ndarray]:
        """The obstacles' world-aligned bounding boxes (they do not move while checking), as
        centres and half sizes (3, 1, obstacles): coordinates first, so NumPy's loops run
        along the obstacles. Kept for the poses they were computed at: most obstacles stay
        where they are from one sweep to the next, and the same poses give the same boxes."""
        d = self.scene.data
        ids = mode.obstacles
        rot = d.geom_xmat.take(ids, axis=0).reshape(-1, 3, 3)
        pos = d.geom_xpos.take(ids, axis=0)
        key = (ids.tobytes(), rot.tobytes(), pos.tobytes())
        cached = self._boxes.get(key)
        if cached is None:
            aabb = mode.obstacle_aabb
            centre = (rot @ aabb[:, :3, None])[:, :, 0]
            centre += pos
            half = (np.abs(rot) @ aabb[:, 3:, None])[:, :, 0]
            if len(self._boxes) >= 64:  # poses of an earlier state: not coming back soon
                self._boxes.clear()
            cached = self._boxes[key] = (
                centre.T[:, None, :].copy(),
                half.T[:, None, :].copy(),
            )
        return cached

    def _mode(self, held: str | None, allowed: str | None, margin: float) -> _Mode:
        """What ``check_mode`` sets, for one held object, allowed object and margin."""
        m = self.scene.model
        movers = self.robot_geoms.copy()
        moving = self.moved_by.any(axis=0)
        moved_by = self.moved_by.copy()
        held_geoms = np.zeros(m.ngeom, dtype=bool)
        if held is not None:
            movers |= self.object_geoms[held]
            held_geoms = self.object_geoms[held] & self.collidable
            moving = moving | held_geoms
            moved_by |= held_geoms  # the held object moves with the hand: every joint moves it
        obstacles = self.collidable & ~movers
        allowed_geoms = (
            self.object_geoms[allowed] & obstacles
            if allowed is not None
            else np.zeros(m.ngeom, dtype=bool)
        )
        contype = np.where(obstacles, np.where(allowed_geoms, 2, 1), 0).astype(m.geom_contype.dtype)
        conaffinity = np.where(
            self.collidable & movers, np.where(self.finger_geoms, 1, 3), 0
        ).astype(m.geom_conaffinity.dtype)
        moving_ids = np.flatnonzero(moving)
        margins = np.zeros(m.ngeom)
        margins[moving_ids] = margin
        moving_by = moved_by[:, moving_ids]
        obstacle_ids = np.flatnonzero(obstacles)
        return _Mode(
            contype=contype,
            conaffinity=conaffinity,
            margin=margins,
            bodies=self._body_values(contype, conaffinity, margins),
            is_mover=self.collidable & movers,
            moving=moving_ids,
            moving_by=moving_by,
            moving_rbound=m.geom_rbound[moving_ids],
            # The last arm joint that moves each (joints move everything after them).
            deepest=moving_by.shape[0] - 1 - np.argmax(moving_by[::-1], axis=0),
            # r_i: how far any point of the robot joint i moves can be from its anchor.
            reach=np.where(self.moved_by, self._chain_reach, 0.0).max(axis=1),
            held_geoms=held_geoms,
            obstacles=obstacle_ids,
            # Never the fingers and the allowed object (they may touch).
            box_offset=np.where(
                np.outer(self.finger_geoms[moving_ids], allowed_geoms[obstacle_ids]), np.inf, 0.0
            ),
            # Each moving geom's box in its own frame: centre (n, 3, 1) and half sizes (n, 3).
            moving_aabb=np.ascontiguousarray(m.geom_aabb[moving_ids]),
            obstacle_aabb=np.ascontiguousarray(m.geom_aabb[obstacle_ids]),
            gap=np.empty((3, len(moving_ids), len(obstacle_ids))),  # scratch for the bound
        )

    def physics_mode(self) -> None:
        m = self.scene.model
        m.geom_contype[:] = self.physics_contype
        m.geom_conaffinity[:] = self.physics_conaffinity
        m.geom_margin[:] = self.physics_margin
        m.body_contype[:], m.body_conaffinity[:], m.body_margin[:] = self.physics_body

    def settle_mode(self, active: Iterable[str]) -> None:
        """Contact bits for settling a released object: only the ``active`` objects (the
        released one and those it could reach, ``Releaser.settling_objects``) collide, with each
        other, the table and receptacles, the robot and the other objects; the robot and the
        other objects are held still, so their contacts with each other or with the table
        cannot change what the active objects do. Static geoms get contype 1, active objects
        contype 1 and conaffinity 1|2, robot and held-still objects contype 2; no other
        conaffinity is set, so only pairs with an active object collide."""
        m = self.scene.model
        key = frozenset(active)
        cached = self._settle.get(key)
        if cached is None:
            moving = np.zeros(m.ngeom, dtype=bool)
            for name in key:
                moving |= self.object_geoms[name]
            objects = np.any(list(self.object_geoms.values()), axis=0)
            held_still = self.robot_geoms | objects
            contype = np.where(self.collidable, np.where(held_still & ~moving, 2, 1), 0)
            conaffinity = np.where(self.collidable & moving, 3, 0)
            contype = contype.astype(m.geom_contype.dtype)
            conaffinity = conaffinity.astype(m.geom_conaffinity.dtype)
            cached = self._settle[key] = (
                contype,
                conaffinity,
                self._body_values(contype, conaffinity, self.physics_margin),
            )
        contype, conaffinity, bodies = cached
        m.geom_contype[:] = contype
        m.geom_conaffinity[:] = conaffinity
        m.geom_margin[:] = self.physics_margin
        m.body_contype[:], m.body_conaffinity[:], m.body_margin[:] = bodies

    def _body_values(
        self, contype: np.ndarray, conaffinity: np.ndarray, margin: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """MuJoCo's broad phase filters body pairs by per-body bits and margins that the
        compiler derived from the geoms (an OR of their bits, the largest margin): they must be
        derived again from the geoms' values set for checking, or pairs within a margin set at
        run time are never collided."""
        m = self.scene.model
        body_contype = np.zeros(m.nbody, dtype=m.body_contype.dtype)
        body_conaffinity = np.zeros(m.nbody, dtype=m.body_conaffinity.dtype)
        body_margin = np.zeros(m.nbody)
        np.bitwise_or.at(body_contype, m.geom_bodyid, contype)
        np.bitwise_or.at(body_conaffinity, m.geom_bodyid, conaffinity)
        np.maximum.at(body_margin, m.geom_bodyid, margin)
        return body_contype, body_conaffinity, body_margin

    def _box_clearance(self) -> float:
        """A lower bound on the distance between the moving geoms and the obstacles: each
        moving geom's world-aligned bounding box (its own box, turned as it is now) against
        each obstacle's. Boxes that contain two geoms are no closer than the geoms are."""
        d = self.scene.data
        rot = d.geom_xmat.take(self._moving, axis=0).reshape(-1, 3, 3)
        box = self._moving_aabb
        centre = np.matmul(rot, box[:, :3, None])[:, :, 0]
        centre += d.geom_xpos.take(self._moving, axis=0)
        half = np.matmul(np.abs(rot, out=rot), box[:, 3:, None])[:, :, 0]
        gap = np.subtract(centre.T[:, :, None], self._obstacle_centre, out=self._gap)
        np.abs(gap, out=gap)
        gap -= self._obstacle_half
        gap -= half.T[:, :, None]
        np.maximum(gap, 0.0, out=gap)
        gap *= gap
        dist = gap[0] + gap[1]
        dist += gap[2]
        np.sqrt(dist, out=dist)
        dist += self._box_offset
        return float(dist.min(initial=np.inf))

    def probe(self, near: bool = False) -> tuple[float, Collision | None]:
        """In check mode, at the current kinematics: a lower bound on the distance between the
        movers and the obstacles, and the deepest penetration beyond PENETRATION_TOL, if any
        (as ``penetration`` reports it).

        First the movers' world-aligned boxes against the obstacles'; where that bound is below
        the margin, one ``mj_collision`` with the margin: MuJoCo reports every pair closer than
        the margin with its signed distance (the margin where none is). Box-box pairs are the
        exception (MuJoCo's box-box routine reports wrong distances with a margin, too large
        by up to 2 cm in our tests and bogus depths when boxes touch): for them the mover
        box's bounding sphere against the box counts, and where that may touch, the
        penetration is decided by a collision without margins. With ``near`` (the last probe
        found something within the margin), the boxes are skipped: they would not help."""
        m, d = self.scene.model, self.scene.data
        if not near:
            bound = self._box_clearance()
            if bound >= self.margin:
                return bound, None
        mujoco.mj_collision(m, d)
        n = d.ncon
        if n == 0:
            return self.margin, None
        contact = d.contact
        geom = contact.geom[:n]
        dist = contact.dist[:n]
        boxes = self._is_box[geom[:, 0]] & self._is_box[geom[:, 1]]
        if boxes.any():
            mover, obstacle = self._sides(geom[boxes])
            dist = dist.copy()
            dist[boxes] = self._sphere_box_distance(mover, obstacle)
            if dist[boxes].min() <= 0.0:
                m.geom_margin[self._moving] = 0.0
                try:
                    return 0.0, self.penetration()
                finally:
                    m.geom_margin[self._moving] = self.margin
        k = int(dist.argmin())
        nearest = float(dist[k])
        if nearest < -PENETRATION_TOL:
            return 0.0, self._collision(geom[k], -nearest)
        return max(nearest, 0.0), None

    def _sides(self, geom: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The mover and the obstacle of each contact's geom pair (rows of ``geom``)."""
        first_moves = self._is_mover[geom[:, 0]]
        mover = np.where(first_moves, geom[:, 0], geom[:, 1])
        return mover, np.where(first_moves, geom[:, 1], geom[:, 0])

    def _collision(self, pair: np.ndarray, depth: float) -> Collision:
        """The collision of a contact's geom pair, named as the feedback names them."""
        g1, g2 = int(pair[0]), int(pair[1])
        mover, obstacle = (g1, g2) if self._is_mover[g1] else (g2, g1)
        return Collision(self.geom_label[mover], self.geom_label[obstacle], depth)

    def _sphere_box_distance(self, spheres: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Distance from the bounding spheres of geoms ``spheres`` to the boxes ``boxes``
        (negative where they overlap): a lower bound on the geoms' distance."""
        m, d = self.scene.model, self.scene.data
        rel = d.geom_xpos[spheres] - d.geom_xpos[boxes]
        local = np.einsum("nji,nj->ni", d.geom_xmat[boxes].reshape(-1, 3, 3), rel)
        outside = np.maximum(np.abs(local) - m.geom_size[boxes], 0.0)
        return np.sqrt((outside * outside).sum(axis=1)) - m.geom_rbound[spheres]

    def penetration(self) -> Collision | None:
        """The deepest mover-obstacle penetration beyond PENETRATION_TOL at the current
        kinematics, by a collision with the contact settings as they are (``probe`` calls it
        with the margins off)."""
        m, d = self.scene.model, self.scene.data
        mujoco.mj_collision(m, d)
        n = d.ncon
        if n == 0:
            return None
        dist = d.contact.dist[:n]
        k = int(np.argmin(dist))
        if dist[k] >= -PENETRATION_TOL:
            return None
        return self._collision(d.contact.geom[k], float(-dist[k]))


def _geom_labels(scene: Scene, body_names: list[str]) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Each geom's name in feedback ("the gripper", "the basket", an object's name), and which
    geoms are the robot's and which its fingers'."""
    m = scene.model
    labels: list[str] = []
    robot = np.zeros(m.ngeom, dtype=bool)
    fingers = np.zeros(m.ngeom, dtype=bool)
    object_of = {f"{o.name}_root": o.name for o in scene.task.objects}
    receptacle_of = {f"{r.name}_root": r.name for r in scene.task.receptacles}
    for g, body in enumerate(body_names):
        if body.startswith(("robot0_", "gripper0_", "fixed_mount0_")):
            robot[g] = True
            fingers[g] = body in FINGER_BODIES
            labels.append("the gripper" if body.startswith("gripper0_") else "the arm")
        elif body in object_of:
            labels.append(object_of[body])
        elif body in receptacle_of:
            labels.append(f"the {receptacle_of[body]}")
        elif body == "table":
            labels.append("the table")
        else:
            labels.append("the floor" if m.geom(g).name == "floor" else f"the {body}")
    return labels, robot, fingers


def _moved_by(m: mujoco.MjModel, arm_joints: np.ndarray) -> np.ndarray:
    """(joints, geoms): whether each arm joint moves each geom (it is on the geom's body or an
    ancestor's)."""
    moved_by = np.zeros((len(arm_joints), m.ngeom), dtype=bool)
    for g in range(m.ngeom):
        body = int(m.geom_bodyid[g])
        while body > 0:
            for i, j in enumerate(arm_joints):
                if int(m.jnt_bodyid[j]) == body:
                    moved_by[i, g] = True
            body = int(m.body_parentid[body])
    return moved_by
