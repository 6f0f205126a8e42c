"""Ruckig time-parameterisation of straight joint-space segments under the Panda's limits."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Franka Emika Panda joint limits (datasheet), scaled for smooth, conservative motion.
PANDA_MAX_VELOCITY = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
PANDA_MAX_ACCELERATION = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
PANDA_MAX_JERK = np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0])
VELOCITY_SCALE, ACCELERATION_SCALE, JERK_SCALE = 0.5, 0.3, 0.1


@dataclass(frozen=True)
class Limits:
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray


DEFAULT_LIMITS = Limits(
    PANDA_MAX_VELOCITY * VELOCITY_SCALE,
    PANDA_MAX_ACCELERATION * ACCELERATION_SCALE,
    PANDA_MAX_JERK * JERK_SCALE,
)


class TimingError(RuntimeError):
    """Ruckig could not time a segment (a fault of the motion stack, not of the plan)."""


@dataclass(frozen=True)
class Segment:
    """A rest-to-rest motion along a piecewise-linear joint path (two or more waypoints).

    Ruckig times the path parameter s in [0, 1]; each piece spans an equal share of s. The
    limits on s are the joint limits divided by the largest rate dq/ds of any piece, so every
    joint stays within its velocity, acceleration and jerk limits along every piece. (Between
    pieces of a vertical move the direction turns by a fraction of a degree.)"""

    waypoints: np.ndarray  # (n, 7)
    duration: float
    trajectory: object  # ruckig.Trajectory of s, or None for a zero-length segment

    @property
    def start(self) -> np.ndarray:
        return self.waypoints[0]

    @property
    def end(self) -> np.ndarray:
        return self.waypoints[-1]

    def point(self, s: float) -> np.ndarray:
        """The configuration at path parameter s in [0, 1]."""
        pieces = len(self.waypoints) - 1
        u = min(max(s, 0.0), 1.0) * pieces
        k = min(int(u), pieces - 1)
        return self.waypoints[k] + (u - k) * (self.waypoints[k + 1] - self.waypoints[k])

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.trajectory is None:
            zero = np.zeros(self.waypoints.shape[1])
            return self.start.copy(), zero, zero.copy()
        s, sd, sdd = self.trajectory.at_time(float(np.clip(t, 0.0, self.duration)))  # type: ignore[attr-defined]
        pieces = len(self.waypoints) - 1
        k = min(int(min(max(s[0], 0.0), 1.0) * pieces), pieces - 1)
        rate = (self.waypoints[k + 1] - self.waypoints[k]) * pieces  # dq/ds on this piece
        return self.point(s[0]), rate * sd[0], rate * sdd[0]


class SegmentTimer:
    """Times joint paths; one Ruckig instance reused for every segment."""

    def __init__(self, limits: Limits = DEFAULT_LIMITS) -> None:
        from ruckig import InputParameter, Ruckig

        self.limits = limits
        self._limits = np.stack([limits.velocity, limits.acceleration, limits.jerk])  # (3, 7)
        self._otg = Ruckig(1)
        self._inp = InputParameter(1)
        self._inp.current_position = [0.0]
        self._inp.current_velocity = [0.0]
        self._inp.current_acceleration = [0.0]
        self._inp.target_position = [1.0]
        self._inp.target_velocity = [0.0]
        self._inp.target_acceleration = [0.0]

    def segment(self, start: np.ndarray, end: np.ndarray) -> Segment:
        return self.path(np.stack([np.asarray(start, dtype=float), np.asarray(end, dtype=float)]))

    def path(self, waypoints: np.ndarray) -> Segment:
        from ruckig import Result, Trajectory

        waypoints = np.asarray(waypoints, dtype=float)
        if not np.isfinite(waypoints).all():
            raise TimingError("a path has non-finite joint positions")
        rates = np.abs(np.diff(waypoints, axis=0)).max(axis=0) * (len(waypoints) - 1)  # max |dq/ds|
        if float(rates.max()) < 1e-12:
            return Segment(waypoints, 0.0, None)
        moving = rates > 1e-12
        # Each limit over the moving joints' rates, all three at once (usually every joint moves).
        ratios = self._limits / rates if moving.all() else self._limits[:, moving] / rates[moving]
        velocity, acceleration, jerk = ratios.min(axis=1).tolist()
        inp = self._inp
        inp.max_velocity = [velocity]
        inp.max_acceleration = [acceleration]
        inp.max_jerk = [jerk]
        trajectory = Trajectory(1)
        result = self._otg.calculate(inp, trajectory)
        if result not in (Result.Working, Result.Finished):
            raise TimingError(f"Ruckig could not time a segment: {result}")
        return Segment(waypoints, float(trajectory.duration), trajectory)
