"""Collision checks in MuJoCo: the arm, the gripper and a held object against everything else.

For checking, geoms are split into *movers* (the robot and the held object) and *obstacles*
(table, floor, receptacles and the other objects) through MuJoCo's contype/conaffinity bits, so
``mj_collision`` only reports mover-obstacle pairs; physics (settling a released object) puts
the model's own bits back.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from vlmplan.tasks.scene import Scene

PENETRATION_TOL = 0.002  # m: resting contacts and grazes shallower than this are not collisions
FINGER_BODIES = (
    "gripper0_right_leftfinger",
    "gripper0_right_rightfinger",
    "gripper0_right_finger_joint1_tip",
    "gripper0_right_finger_joint2_tip",
)


@dataclass(frozen=True)
class Collision:
    mover: str  # "the gripper", "the arm" or the held object's name
    obstacle: str  # "the table", "the basket", an object's name
    depth: float


class CollisionWorld:
    def __init__(self, scene: Scene) -> None:
        m = scene.model
        self.scene = scene
        self.physics_contype = m.geom_contype.copy()
        self.physics_conaffinity = m.geom_conaffinity.copy()
        collidable = (self.physics_contype != 0) | (self.physics_conaffinity != 0)
        body_names = [m.body(int(b)).name for b in m.geom_bodyid]
        self.geom_label: list[str] = []
        self.robot_geoms = np.zeros(m.ngeom, dtype=bool)
        self.finger_geoms = np.zeros(m.ngeom, dtype=bool)
        self.object_geoms: dict[str, np.ndarray] = {}
        object_of = {f"{o.name}_root": o.name for o in scene.task.objects}
        receptacle_of = {f"{r.name}_root": r.name for r in scene.task.receptacles}
        for g, body in enumerate(body_names):
            if body.startswith(("robot0_", "gripper0_", "fixed_mount0_")):
                self.robot_geoms[g] = True
                self.finger_geoms[g] = body in FINGER_BODIES
                self.geom_label.append("the gripper" if body.startswith("gripper0_") else "the arm")
            elif body in object_of:
                self.geom_label.append(object_of[body])
            elif body in receptacle_of:
                self.geom_label.append(f"the {receptacle_of[body]}")
            elif body == "table":
                self.geom_label.append("the table")
            else:
                self.geom_label.append("the floor" if m.geom(g).name == "floor" else f"the {body}")
        for obj in scene.task.objects:
            self.object_geoms[obj.name] = np.array(
                [object_of.get(b) == obj.name for b in body_names]
            )
        self.collidable = collidable

    def check_mode(self, held: str | None) -> None:
        """Movers: contype 0, conaffinity 1; obstacles: contype 1, conaffinity 0."""
        m = self.scene.model
        movers = self.robot_geoms.copy()
        if held is not None:
            movers |= self.object_geoms[held]
        m.geom_contype[:] = np.where(self.collidable & ~movers, 1, 0)
        m.geom_conaffinity[:] = np.where(self.collidable & movers, 1, 0)

    def physics_mode(self) -> None:
        m = self.scene.model
        m.geom_contype[:] = self.physics_contype
        m.geom_conaffinity[:] = self.physics_conaffinity

    def first_collision(self, allowed_object: str | None = None) -> Collision | None:
        """Collide the current configuration (positions already set) and report the deepest
        mover-obstacle penetration, ignoring the fingers touching ``allowed_object``.

        (No contact margins: MuJoCo's box-box routine reports bogus depths with a margin when
        boxes touch, so clearances cannot be read off safely; sweeps step at a fixed stride.)"""
        m, d = self.scene.model, self.scene.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        n = d.ncon
        if n == 0:
            return None
        dist = d.contact.dist[:n]
        hits = np.flatnonzero(dist < -PENETRATION_TOL)
        if hits.size == 0:
            return None
        geoms = d.contact.geom[:n]
        worst: Collision | None = None
        for i in hits:
            g1, g2 = int(geoms[i, 0]), int(geoms[i, 1])
            mover, obstacle = (g1, g2) if m.geom_conaffinity[g1] else (g2, g1)
            if (
                allowed_object is not None
                and self.finger_geoms[mover]
                and self.object_geoms[allowed_object][obstacle]
            ):
                continue
            if worst is None or -dist[i] > worst.depth:
                worst = Collision(
                    self.geom_label[mover], self.geom_label[obstacle], float(-dist[i])
                )
        return worst
