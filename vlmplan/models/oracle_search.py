"""The oracle's privileged search: an order that satisfies every rule, and placements that the
motion planner accepts, found by simulating the whole plan on a scratch copy of the scene."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from vlmplan.models.base import Sandbox
from vlmplan.parsing import Action
from vlmplan.tasks import layout
from vlmplan.tasks.rules import In, LogicalSequence, PlaceEvent
from vlmplan.tasks.scene import Scene, SceneState, footprint
from vlmplan.tasks.spec import Receptacle, TaskSpec

GRID_STEP = 0.012  # m between candidate placements
WALL_MARGIN = 0.004  # m kept between a footprint and a receptacle's inner boundary
MAX_PLACE_TRIES = 30  # simulated attempts per object before the oracle gives up on it
THETAS = (0.0, math.pi / 2, math.pi / 4, -math.pi / 4)
PACKINGS = ("far", "rim", "rows")
STAGING_CENTRE = (0.5 * (layout.STAGING_X[0] + layout.STAGING_X[1]), 0.0)


def target_receptacles(task: TaskSpec) -> dict[str, str]:
    """Where each object must end: its ``in`` rule, else the task's first receptacle."""
    targets = {name: task.receptacles[0].name for name in task.object_names}
    for rule in task.rules:
        if isinstance(rule, In):
            targets[rule.a] = rule.receptacle
    return targets


def find_order(
    task: TaskSpec, prefix: Sequence[PlaceEvent], remaining: Sequence[str], first: str | None = None
) -> list[str] | None:
    """An order of ``remaining`` that, after ``prefix``, satisfies every rule (depth first,
    largest objects first where the rules leave a choice, since they are the hardest to fit;
    deterministic). ``first`` must come first."""
    targets = target_receptacles(task)
    size = {o.name: o.size[0] * o.size[1] for o in task.objects}
    remaining = sorted(remaining, key=lambda o: (-size[o], task.object_names.index(o)))
    names = task.object_names
    rules = task.rules

    def seq_of(order: list[str]) -> LogicalSequence:
        return LogicalSequence.from_events(
            [*prefix, *(PlaceEvent(o, targets[o]) for o in order)], names
        )

    def dfs(order: list[str], left: list[str]) -> list[str] | None:
        seq = seq_of(order)
        if not all(rule.can_still_hold(seq) for rule in rules):
            return None
        if not left:
            return order if not any(rule.violated(seq) for rule in rules) else None
        for obj in left:
            if first is not None and not order and obj != first:
                continue
            found = dfs([*order, obj], [o for o in left if o != obj])
            if found is not None:
                return found
        return None

    return dfs([], list(remaining))


@dataclass
class OraclePlan:
    actions: list[Action]
    complete: bool  # every object ends in its receptacle (as simulated)
    note: str = ""
    # After each simulated action: (state bytes, placements so far) -> index of the next action.
    # The simulation is deterministic, so a live run that follows the plan meets these states.
    checkpoints: list[tuple[bytes, tuple[PlaceEvent, ...], int]] = field(default_factory=list)


class OracleSearch:
    """Plans on a scratch scene; the live scene is only read."""

    def __init__(self, task: TaskSpec, sandbox: Sandbox) -> None:
        self.task = task
        self.sandbox = sandbox
        self.scratch: Scene = sandbox.scene
        self._strategy = PACKINGS[0]

    def plan(self, live: SceneState, executed: Sequence[PlaceEvent]) -> OraclePlan:
        """A full plan from the live state, given the placements executed so far. Packing
        strategies are tried in turn until one places every object."""
        best: OraclePlan | None = None
        for strategy in PACKINGS:
            found = self._plan(live, executed, strategy)
            if found.complete:
                return found
            if best is None or len(found.actions) > len(best.actions):
                best = found
        assert best is not None
        return best

    def _plan(self, live: SceneState, executed: Sequence[PlaceEvent], strategy: str) -> OraclePlan:
        self._strategy = strategy
        self.sandbox.load(live)  # simulated as the live run executes (its release semantics)
        task, scene = self.task, self.scratch
        targets = target_receptacles(task)
        done = {
            o for o in task.object_names if scene.receptacle_of(o) == targets[o] and o != scene.held
        }
        remaining = [o for o in task.object_names if o not in done]
        order = find_order(task, executed, remaining, first=scene.held)
        note = ""
        if order is None:
            order = ([scene.held] if scene.held else []) + [o for o in remaining if o != scene.held]
            note = "no order satisfies every rule from here; placing the rest anyway"
        actions: list[Action] = []
        events = list(executed)
        checkpoints: list[tuple[bytes, tuple[PlaceEvent, ...], int]] = []
        for obj in order:
            if scene.held != obj:
                outcome = self.sandbox.pick(obj)
                if not outcome.success:
                    return OraclePlan(
                        actions, False, f"cannot pick {obj}: {outcome.feedback}", checkpoints
                    )
                actions.append(Action("pick", (obj,), {}))
                checkpoints.append((scene.state_bytes(), tuple(events), len(actions)))
            placed = self._place_somewhere(obj, task.receptacle(targets[obj]))
            if placed is None:
                return OraclePlan(
                    actions,
                    False,
                    f"found no placement for {obj} in the {targets[obj]}",
                    checkpoints,
                )
            actions.append(placed)
            pos = scene.object_pose(obj).pos
            events.append(PlaceEvent(obj, scene.logical_receptacle_of_point((pos[0], pos[1]))))
            checkpoints.append((scene.state_bytes(), tuple(events), len(actions)))
        return OraclePlan(actions, True, note, checkpoints)

    def _place_somewhere(self, obj: str, rec: Receptacle) -> Action | None:
        """The first candidate the motion planner accepts; rejections for overlap are cheap
        (before any IK), so only the costly ones count against MAX_PLACE_TRIES."""
        costly = 0
        scene = self.scratch
        inside = [o for o in self.task.object_names if o != obj and scene.receptacle_of(o)]
        for x, y, theta in self._candidates(obj, rec):
            x, y, theta = round(x, 3), round(y, 3), round(theta, 3)
            snap = self.sandbox.snapshot()
            outcome = self.sandbox.place(obj, x, y, theta)
            if outcome.success and self._at_rest_in_place(obj, rec, inside):
                return Action("place", (obj,), {"x": x, "y": y, "theta": theta})
            if outcome.success:  # settled out of place (no release checks): try the next one
                self.sandbox.restore(snap)
                continue
            if outcome.motion_s > 0.002:
                costly += 1
                if costly >= MAX_PLACE_TRIES:
                    break
        return None

    def _at_rest_in_place(self, obj: str, rec: Receptacle, inside: list[str]) -> bool:
        """Without release checks a place succeeds wherever the object settles: the oracle
        keeps it only if the object rests in its receptacle and every object that was in one
        still is."""
        if self.sandbox.release_checks:
            return True  # the executor rejected any release that moved things
        scene = self.scratch
        return scene.receptacle_of(obj) == rec.name and all(
            scene.receptacle_of(o) is not None for o in inside
        )

    def _score(self, x: float, y: float, cx: float, cy: float) -> float:
        return _packing_score(self._strategy, x, y, cx, cy)

    def _candidates(self, obj: str, rec: Receptacle) -> list[tuple[float, float, float]]:
        """Placements whose footprint fits inside the receptacle and does not surely overlap an
        object already there, packed from the rim inwards (so later objects still find room).
        The motion planner has the last word on each."""
        scene = self.scratch
        spec = self.task.object(obj)
        others = [
            (np.asarray(scene.object_pose(o.name).pos[:2]), 0.5 * o.width)
            for o in self.task.objects
            if o.name != obj and scene.held != o.name and scene.receptacle_of(o.name) == rec.name
        ]
        cx, cy = rec.center
        ext = rec.half_extent
        gx, gy = np.meshgrid(
            np.arange(cx - ext[0], cx + ext[0] + 1e-9, GRID_STEP),
            np.arange(cy - ext[1], cy + ext[1] + 1e-9, GRID_STEP),
            indexing="ij",
        )
        grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
        inscribed = 0.5 * spec.width
        out = []
        for theta in THETAS[: 1 if spec.geometry.round else len(THETAS)]:
            local = footprint(spec, 0.0, 0.0, theta)
            inside = np.all(
                rec.contains_xy(grid[:, None, :] + local[None], margin=WALL_MARGIN), axis=1
            )
            ok = inside.copy()
            for centre, radius in others:
                ok &= np.hypot(*(grid - centre).T) >= inscribed + radius
            for x, y in grid[ok]:
                out.append(
                    (
                        self._score(x, y, cx, cy),
                        math.atan2(y - cy, x - cx),
                        float(x),
                        float(y),
                        theta,
                    )
                )
        out.sort()
        return [(x, y, t) for _, _, x, y, t in out]


def _packing_score(strategy: str, x: float, y: float, cx: float, cy: float) -> float:
    """Lower is tried first. "far": away from the staging area first (what stands there later
    must stay graspable); "rim": the receptacle's edge first; "rows": row by row from a corner."""
    if strategy == "far":
        return -round(math.hypot(x - STAGING_CENTRE[0], y - STAGING_CENTRE[1]), 6)
    if strategy == "rim":
        return -round(math.hypot(x - cx, y - cy), 6)
    return round(math.floor((y - cy + 1.0) / 0.06) * 10.0 + (x - cx), 6)
