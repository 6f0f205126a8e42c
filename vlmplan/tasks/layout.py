"""Where things are on the table: one layout shared by the four tasks (``docs/tasks.md``).

World frame: x forward from the robot, z up, origin at the table's centre; the table top is at
``TABLE_TOP_Z``. The Panda's base sits at ``ROBOT_BASE_XY``, as every task description says.
"""

from __future__ import annotations

import numpy as np

TABLE_FULL_SIZE = (0.98, 1.2, 0.05)  # length 0.98 puts robosuite's Panda base at x = -0.65
TABLE_TOP_Z = 0.8
ROBOT_BASE_XY = (-0.65, 0.0)

BASKET_CENTER = (-0.27, -0.34)
BASKET_INNER_HALF = (0.14, 0.14)  # inner 0.28 x 0.28 m
BASKET_RIM_HEIGHT = 0.025  # walls from the table: 2 cm above the 5 mm floor
PLATE_CENTER = (-0.27, 0.34)
PLATE_INNER_RADIUS = 0.14
PLATE_RIM_HEIGHT = 0.012

# Staging area: a rectangle in front of the robot, between the receptacles, intersected with
# an annulus around the base where a top-down grasp is comfortably reachable.
STAGING_X = (-0.43, 0.07)
STAGING_Y = (-0.18, 0.18)
REACH_MIN = 0.32
REACH_MAX = 0.70
# Clearance kept between the footprints of staged objects, and to a receptacle's outer edge.
STAGING_GAP = 0.012
RECEPTACLE_GAP = 0.03  # room for a finger between an object and a receptacle's wall


def distance_to_base(xy: np.ndarray) -> np.ndarray:
    d = np.asarray(xy, dtype=float) - np.asarray(ROBOT_BASE_XY)
    return np.hypot(d[..., 0], d[..., 1])
