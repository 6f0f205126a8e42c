"""The approach search: top-down arm configurations above a grasp or release pose and the
vertical paths down to it, by batched IK."""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np

from vlmplan.motion.gripper import grasp_yaw_candidates
from vlmplan.motion.kinematics import PandaKinematics, top_down_pose
from vlmplan.motion.plans import Candidates, target_seed, wrap_angle
from vlmplan.tasks import layout
from vlmplan.tasks.scene import Scene

TRAVEL_Z = layout.TABLE_TOP_Z + 0.28  # TCP height for moves between objects
APPROACH_CLEARANCE = 0.10  # above the grasp or release pose, when TRAVEL_Z is out of reach
VERTICAL_STEP = 0.05  # m between IK levels of a vertical approach or lift
VERTICAL_TOL = 0.004  # m the hand may stray from the vertical line between levels
QUICK_IK_ITERATIONS = 6  # a first IK pass for the above poses (see _above_solutions)...
QUICK_TURN_EXCESS = 0.5  # rad: ...of the candidates whose turned seed is this near the limits


# An IK solution per candidate: the candidate's index and its joint vector.
Found = list[tuple[int, np.ndarray]]


class ApproachSearch:
    """IK candidates for a top-down approach, best first."""

    def __init__(self, scene: Scene, kin: PandaKinematics) -> None:
        self.scene = scene
        self.kin = kin

    def grasp_yaws(self, obj: str, obj_yaw: float) -> list[float]:
        """Closing-axis yaws that grip the object across a side that fits, each with its twin
        (the hand turned half a turn), so the wrist can take whichever its limits allow."""
        yaws = []
        for b in grasp_yaw_candidates(self.scene.task.object(obj), obj_yaw):
            yaws += [wrap_angle(b), wrap_angle(b + math.pi)]
        return yaws

    def grasp_paths(self, xyz: np.ndarray, yaws: list[float], q0: np.ndarray) -> Candidates:
        """For each yaw that IK reaches: the vertical path from the grasp pose up to the travel
        height, as joint waypoints (bottom first), best candidate first."""
        poses = [top_down_pose(xyz, yaw) for yaw in yaws]
        return self.vertical_paths(poses, q0, xyz).map(lambda c: (yaws[c[0]], c[1]))

    def vertical_paths(
        self, low_poses: list[np.ndarray], q0: np.ndarray, xyz: np.ndarray
    ) -> Candidates:
        """IK above each pose (seeded from q0), then at levels down to the pose every
        VERTICAL_STEP, all in one batch seeded from the candidate's above solution moved
        along its vertical (``PandaKinematics.vertical_rates``), so the hand moves on a
        straight vertical line between the levels."""
        found, rest, top_z = self._above_solutions(low_poses, q0, xyz)
        first = self._levels(low_poses, found, q0, top_z) if found else []
        if rest is None:
            return Candidates(first)

        def more() -> list:
            late = rest()
            return self._levels(low_poses, late, q0, top_z) if late else []

        return Candidates(first, more)

    def _levels(
        self,
        low_poses: list[np.ndarray],
        found: Found,
        q0: np.ndarray,
        top_z: float,
    ) -> list:
        """The vertical paths of the candidates ``found`` (index, above solution), best first."""
        targets, seeds, owners = [], [], []
        along = self.kin.vertical_rates(np.stack([q for _, q in found]))
        for (i, q_above), rate in zip(found, along, strict=True):
            pose = low_poses[i]
            n = max(2, math.ceil((top_z - pose[2, 3]) / VERTICAL_STEP) + 1)
            zs = np.linspace(pose[2, 3], top_z, n)
            levels = np.repeat(pose[None], n, axis=0)
            levels[:, 2, 3] = zs
            targets.append(levels)
            # Each level's seed: the above solution moved along its vertical, within the limits.
            seeds.append(q_above + rate * (zs - top_z)[:, None])
            owners.append(np.full(n, i))
        seed = np.concatenate(seeds)
        np.clip(seed, self.kin.lower, self.kin.upper, out=seed)
        sol = self.kin.solve(np.concatenate(targets), seed)
        owners_arr = np.concatenate(owners)
        out = []
        for i, _ in found:
            rows = np.flatnonzero(owners_arr == i)
            path = self._straighten(sol.q[rows], low_poses[i]) if sol.ok[rows].all() else None
            if path is None:  # a hard case (near the base, a joint at its limit): level by level
                path = self._walk_down(
                    low_poses[i], sol.q[rows[-1]] if sol.ok[rows[-1]] else seed[rows[-1]], top_z
                )
            if path is not None:
                out.append((i, path))
        out.sort(
            key=lambda c: float(np.abs(c[1][-1] - q0).sum() + np.abs(c[1][0] - c[1][-1]).sum())
        )
        return out

    def _walk_down(self, pose: np.ndarray, q_top: np.ndarray, top_z: float) -> np.ndarray | None:
        """Solve the vertical levels one at a time from ``top_z`` (where ``q_top`` is), each
        seeded by the one above."""
        n = max(2, math.ceil((top_z - pose[2, 3]) / (VERTICAL_STEP / 2)) + 1)
        path = [q_top]
        for z in np.linspace(top_z, pose[2, 3], n)[1:]:
            level = pose.copy()
            level[2, 3] = z
            sol = self.kin.solve(level[None], path[-1][None])
            if not sol.ok[0]:
                return None
            path.append(sol.q[0])
        return self._straighten(np.stack(path[::-1]), pose)

    def _tcp_xyz(self, qs: np.ndarray) -> np.ndarray:
        """TCP positions for joint vectors, by MuJoCo's forward kinematics (the arm is restored)."""
        m, d = self.scene.model, self.scene.data
        keep = self.scene.arm_q()
        out = np.empty((len(qs), 3))
        for k, q in enumerate(qs):
            self.scene.set_arm(q)
            mujoco.mj_kinematics(m, d)
            out[k] = d.site_xpos[self.scene.tcp_site]
        self.scene.set_arm(keep)
        return out

    def _straighten(self, path: np.ndarray, pose: np.ndarray) -> np.ndarray | None:
        """Subdivide pieces whose joint-space midpoint strays from the vertical line through
        ``pose`` (the Panda is redundant: big joint changes near the base can bow the path)."""
        for _ in range(5):
            mids = 0.5 * (path[:-1] + path[1:])
            stray = np.hypot(*(self._tcp_xyz(mids)[:, :2] - pose[:2, 3]).T)
            bad = np.flatnonzero(stray > VERTICAL_TOL)
            if bad.size == 0:
                return path
            ends = self._tcp_xyz(path)
            targets = []
            for k in bad:
                level = pose.copy()
                level[2, 3] = 0.5 * (ends[k, 2] + ends[k + 1, 2])
                targets.append(level)
            sol = self.kin.solve(np.stack(targets), mids[bad])
            if not sol.ok.all():
                return None
            path = np.insert(path, bad + 1, sol.q, axis=0)
        return None

    def _above_solutions(
        self, low_poses: list[np.ndarray], q0: np.ndarray, xyz: np.ndarray
    ) -> tuple[Found, Callable[[], Found] | None, float]:
        """IK above each pose, at the travel height, or just above the pose where that fails:
        the solutions found, where some rows are still unsolved a function that solves them
        (``None`` otherwise), and the height they are at.

        A first pass gives each row QUICK_IK_ITERATIONS from its turned seed: most candidates
        converge by then, and the others (often a twin the wrist cannot turn to) would hold the
        whole batch to the stall limit. Rows whose turned seed lies more than QUICK_TURN_EXCESS
        beyond a joint limit (a turn the wrist cannot make; 2 of 56 such rows converged in the
        motion benchmark) are left out of it. The rest are solved only if every quick candidate
        fails."""
        heights = (max(TRAVEL_Z, xyz[2] + APPROACH_CLEARANCE), xyz[2] + APPROACH_CLEARANCE)
        for z in heights:
            stacked = np.stack([_at_height(pose, z) for pose in low_poses])
            quick = self._quick_pass(stacked, q0)
            if quick is not None:
                return quick[0], quick[1], float(z)
            sol = self.kin.solve_with_restarts(stacked, q0, rng_seed=target_seed(xyz), turn=True)
            found = [(i, sol.q[i]) for i in range(len(low_poses)) if sol.ok[i]]
            if found:
                return found, None, float(z)
        return [], None, float(heights[-1])

    def _quick_pass(
        self, stacked: np.ndarray, q0: np.ndarray
    ) -> tuple[Found, Callable[[], Found] | None] | None:
        """The first pass of ``_above_solutions`` over the target poses ``stacked``: the
        solutions it found and a function that solves the rows it left (``None`` where it left
        none), or ``None`` where it found none."""
        seeds = self.kin.turned_seeds(stacked, q0, clip=False)
        turnable = np.flatnonzero(self.kin.beyond_limits(seeds) <= QUICK_TURN_EXCESS)
        if not turnable.size:
            return None
        quick = self.kin.solve(stacked[turnable], seeds[turnable], max_iter=QUICK_IK_ITERATIONS)
        if not quick.ok.any():
            return None
        pending = np.setdiff1d(np.arange(len(stacked)), turnable[quick.ok])

        def rest() -> Found:
            sol = self.kin.solve(stacked[pending], self.kin.turned_seeds(stacked[pending], q0))
            return [(int(i), sol.q[k]) for k, i in enumerate(pending) if sol.ok[k]]

        found = [(int(i), quick.q[k]) for k, i in enumerate(turnable) if quick.ok[k]]
        return found, (rest if pending.size else None)


def _at_height(pose: np.ndarray, z: float) -> np.ndarray:
    """``pose`` moved vertically to height ``z``."""
    out = pose.copy()
    out[2, 3] = z
    return out
