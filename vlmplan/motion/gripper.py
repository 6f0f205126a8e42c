"""The Panda gripper's geometry, for grasping and for the graspability of initial conditions.

Seen from above: a fingertip's thickness along the closing axis and width across it; the hand
above the fingers (half extents along and across the closing axis, and the height of its
lowest point above the TCP, from robosuite's Panda hand mesh bounds).
"""

from __future__ import annotations

import numpy as np

from vlmplan.tasks.spec import ObjectSpec

FINGER_THICKNESS = 0.022
FINGER_WIDTH = 0.03
FINGER_MARGIN = 0.010  # open fingers clear a narrow object by this much on each side
MAX_OPENING = 0.08
MAX_HALF_OPENING = 0.04  # each finger's joint fully open (a scene's home posture has it)
RELEASE_OPENING = 0.006  # and open this much beyond an object's width to let go
GRASP_DEPTH = 0.025  # the fingertips close this far below an object's top
TIP_BELOW_TCP = 0.005  # the pads' lowest point below the TCP
PALM_HALF_LENGTH = 0.105
PALM_HALF_WIDTH = 0.034
PALM_ABOVE_TCP = 0.028
GRASP_CLEARANCE = 0.006  # kept between the open fingers or the hand and a neighbour


def grasp_yaw_candidates(spec: ObjectSpec, yaw: float) -> list[float]:
    """Closing-axis yaws a top-down grasp may use (the executor tries the same ones)."""
    if spec.geometry.round:
        return [0.0, np.pi / 2]
    narrow = spec.geometry.narrow_axis(spec.size)
    if narrow is None:  # square: either way across
        return [yaw, yaw + np.pi / 2]
    return [yaw] if narrow == 0 else [yaw + np.pi / 2]  # close across the narrow axis
