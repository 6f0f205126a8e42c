"""Initial conditions: 50 per task, each from a seed derived from (task, index).

The seed is a hash of the task id and the index, so every process and every run draws the
same conditions, whatever else has been sampled before.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlmplan.concurrency import once
from vlmplan.tasks import layout
from vlmplan.tasks.spec import ObjectSpec, TaskSpec

N_INITIAL_CONDITIONS = 50
_MAX_ATTEMPTS = 2000
SAMPLER_VERSION = 1  # bump when sampling changes; the shipped file is then regenerated
CONDITIONS_FILE = Path(__file__).with_name("initial_conditions.json")


class TrialIndexError(ValueError):
    """A trial index outside the task's initial conditions."""


@dataclass(frozen=True)
class InitialCondition:
    """Where each object starts: name -> (x, y, z, yaw), in the order of the task's objects."""

    task: str
    index: int
    poses: tuple[tuple[str, tuple[float, float, float, float]], ...]

    def as_dict(self) -> dict[str, tuple[float, float, float, float]]:
        return dict(self.poses)


def condition_seed(task_id: str, index: int) -> int:
    digest = hashlib.sha256(f"vlmplan/{task_id}/{index}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def _disc_hits_rect(
    px: float, py: float, r: float, cx: float, cy: float, yaw: float, hl: float, hw: float
) -> bool:
    """Whether a disc meets a rectangle centred at (cx, cy), half length hl along ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = px - cx, py - cy
    u, v = dx * c + dy * s, -dx * s + dy * c
    return bool(np.hypot(max(abs(u) - hl, 0.0), max(abs(v) - hw, 0.0)) < r)


def grasp_yaw_candidates(spec: ObjectSpec, yaw: float) -> list[float]:
    """Closing-axis yaws a top-down grasp may use (the executor tries the same ones)."""
    if spec.shape in ("sphere", "cylinder"):
        return [0.0, np.pi / 2]
    if spec.shape == "box" and abs(spec.size[0] - spec.size[1]) < 1e-6:
        return [yaw, yaw + np.pi / 2]
    if spec.shape == "box" and spec.size[0] < spec.size[1]:
        return [yaw]
    return [yaw + np.pi / 2]  # long along x: close across y


def _grasp_clear(
    spec: ObjectSpec,
    x: float,
    y: float,
    yaw: float,
    others: list[tuple[float, float, float, float]],
) -> bool:
    """Some top-down grasp orientation keeps the fingers and the palm clear of every other
    object (each given as x, y, enclosing radius, top height above the table)."""
    top = spec.height
    if spec.width >= layout.MAX_OPENING:
        tcp_z, reach = top, layout.MAX_OPENING / 2 + layout.FINGER_THICKNESS
    else:
        tcp_z = top - min(layout.GRASP_DEPTH, top / 2)
        reach = (
            min(layout.MAX_OPENING, spec.width + 2 * layout.FINGER_MARGIN) / 2
            + layout.FINGER_THICKNESS
        )
    palm_z = tcp_z + layout.PALM_ABOVE_TCP
    for axis_yaw in grasp_yaw_candidates(spec, yaw):
        ok = True
        for ox, oy, orad, otop in others:
            grow = orad + layout.GRASP_CLEARANCE
            if _disc_hits_rect(ox, oy, grow, x, y, axis_yaw, reach, layout.FINGER_WIDTH / 2):
                ok = False  # the open fingers come down beside the object
                break
            if otop > palm_z and _disc_hits_rect(
                ox, oy, grow, x, y, axis_yaw, layout.PALM_HALF_LENGTH, layout.PALM_HALF_WIDTH
            ):
                ok = False  # the hand above the fingers
                break
        if ok:
            return True
    return False


def _clear_of_receptacles(task: TaskSpec, spec: ObjectSpec, x: float, y: float) -> bool:
    r = spec.footprint_radius + layout.RECEPTACLE_GAP
    for rec in task.receptacles:
        cx, cy = rec.center
        if rec.kind == "basket":
            hx, hy = rec.half_size[0] + rec.wall, rec.half_size[1] + rec.wall
            dx, dy = max(abs(x - cx) - hx, 0.0), max(abs(y - cy) - hy, 0.0)
            if np.hypot(dx, dy) < r:
                return False
        elif np.hypot(x - cx, y - cy) < rec.radius + rec.wall + r:
            return False
    return True


def _sample(
    task: TaskSpec, rng: np.random.Generator
) -> list[tuple[str, tuple[float, float, float, float]]] | None:
    placed: list[tuple[float, float, float, float]] = []
    poses: dict[str, tuple[float, float, float, float]] = {}
    # Largest first: they are the hardest to fit.
    for spec in sorted(task.objects, key=lambda o: -o.footprint_radius):
        r = spec.footprint_radius
        for _ in range(_MAX_ATTEMPTS):
            x = float(rng.uniform(layout.STAGING_X[0] + r, layout.STAGING_X[1] - r))
            y = float(rng.uniform(layout.STAGING_Y[0] + r, layout.STAGING_Y[1] - r))
            yaw = float(rng.uniform(-np.pi, np.pi))
            dist = float(layout.distance_to_base(np.array([x, y])))
            if not layout.REACH_MIN <= dist <= layout.REACH_MAX:
                continue
            if any(
                np.hypot(x - ox, y - oy) < r + orad + layout.STAGING_GAP
                for ox, oy, orad, _ in placed
            ):
                continue
            if not _clear_of_receptacles(task, spec, x, y):
                continue
            if not _grasp_clear(spec, x, y, yaw, placed):
                continue
            # The new object must not block the grasp of those already placed either.
            ok = True
            for other in poses:
                o = task.object(other)
                ox, oy, _, oyaw = poses[other]
                rest = [p for p in placed if (p[0], p[1]) != (ox, oy)] + [(x, y, r, spec.height)]
                if not _grasp_clear(o, ox, oy, oyaw, rest):
                    ok = False
                    break
            if not ok:
                continue
            placed.append((x, y, r, spec.height))
            poses[spec.name] = (x, y, layout.TABLE_TOP_Z + spec.height / 2, yaw)
            break
        else:
            return None
    return [(o.name, poses[o.name]) for o in task.objects]


@once
def _verifier(task: TaskSpec):
    from vlmplan.motion.executor import MotionExecutor
    from vlmplan.tasks.scene import Scene

    scene = Scene(task)
    return scene, MotionExecutor(scene)


def _every_object_pickable(
    task: TaskSpec, poses: list[tuple[str, tuple[float, float, float, float]]]
) -> bool:
    """The motion planner's word on graspability: each object can be picked from this scene."""
    scene, executor = _verifier(task)
    scene.reset(dict(poses))
    executor.reset()
    for name, _ in poses:
        snap = scene.snapshot()
        outcome = executor.pick(name)
        scene.restore(snap)
        executor.reset()
        if not outcome.success:
            return False
    return True


def sample_initial_condition(task: TaskSpec, index: int) -> InitialCondition:
    """Draw condition ``index`` afresh: rejection sampling from the (task, index) seed, then
    every object must pass a real pick; a failed draw moves on in the same stream."""
    _check_index(task, index)
    rng = np.random.Generator(np.random.PCG64(condition_seed(task.id, int(index))))
    while True:
        poses = _sample(task, rng)
        if poses is not None and _every_object_pickable(task, poses):
            return InitialCondition(task.id, int(index), tuple(poses))


def _check_index(task: TaskSpec, index: object) -> None:
    if (
        not isinstance(index, (int, np.integer))
        or isinstance(index, bool)
        or not 0 <= index < N_INITIAL_CONDITIONS
    ):
        raise TrialIndexError(
            f"trial index {index!r} is out of range: task {task.id!r} has initial conditions 0 to "
            f"{N_INITIAL_CONDITIONS - 1}"
        )


@once
def _stored() -> dict:
    if not CONDITIONS_FILE.exists():
        return {}
    data = json.loads(CONDITIONS_FILE.read_text(encoding="utf-8"))
    return data if data.get("sampler_version") == SAMPLER_VERSION else {}


@once
def initial_condition(task: TaskSpec, index: int) -> InitialCondition:
    """The ``index``-th initial condition of ``task`` (0 to 49), the same on every run.

    Read from the shipped ``initial_conditions.json``, which ``python -m vlmplan.tasks.sampling
    --write`` regenerates (a test checks that it does, bit for bit); sampled afresh when the
    file has no entry for the task."""
    _check_index(task, index)
    stored = _stored().get("tasks", {}).get(task.id)
    if stored is not None:
        poses = tuple((name, tuple(pose)) for name, pose in stored[int(index)])
        return InitialCondition(task.id, int(index), poses)
    return sample_initial_condition(task, int(index))


def all_initial_conditions(task: TaskSpec) -> list[InitialCondition]:
    return [initial_condition(task, i) for i in range(N_INITIAL_CONDITIONS)]


def write_conditions(path: Path | None = None) -> Path:
    """Sample every task's conditions afresh and write them (about a minute)."""
    from vlmplan.tasks import get_task, task_ids

    path = path or CONDITIONS_FILE
    data = {
        "sampler_version": SAMPLER_VERSION,
        "tasks": {
            t: [
                [[n, list(p)] for n, p in sample_initial_condition(get_task(t), i).poses]
                for i in range(N_INITIAL_CONDITIONS)
            ]
            for t in task_ids()
        },
    }
    path.write_text(json.dumps(data) + "\n", encoding="utf-8")
    return path


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="(Re)generate the shipped initial conditions.")
    parser.add_argument("--write", action="store_true", help=f"write {CONDITIONS_FILE.name}")
    if parser.parse_args().write:
        print(write_conditions())
