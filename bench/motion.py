"""Motion benchmark: feasible pick/place sequences on every task, timed per action.

    python bench/motion.py --json [--conditions 2] [--passes 1]

The sequences are the oracle's plans (found on a scratch scene, not timed), executed on the
live scene: every timed action is one the motion planner accepts. Prints one JSON line with
actions, succeeded, per_action_median_s, per_action_mean_s and robot_s (the executed
trajectories' total duration). With ``--passes N`` the whole benchmark runs N times on fresh
scenes and each action counts its fastest pass: on a host whose speed drifts, this filters out
the slow moments (the outcomes must be the same in every pass, or it fails).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vlmplan.models.oracle_search import OracleSearch  # noqa: E402
from vlmplan.motion.executor import MotionExecutor  # noqa: E402
from vlmplan.motion.sandbox import MotionSandbox  # noqa: E402
from vlmplan.tasks import get_task, task_ids  # noqa: E402
from vlmplan.tasks.sampling import initial_condition  # noqa: E402
from vlmplan.tasks.scene import Scene  # noqa: E402


def run(conditions: int = 2, passes: int = 1) -> dict:
    if passes < 1:
        raise ValueError(f"passes must be at least 1, not {passes}")
    times: list[float] = []
    outcomes: list[tuple[bool, float]] = []
    for pass_index in range(passes):
        pass_times, pass_outcomes = _one_pass(conditions)
        if pass_index == 0:
            times, outcomes = pass_times, pass_outcomes
        elif pass_outcomes != outcomes:
            raise RuntimeError("the motion benchmark's outcomes differ between passes")
        else:
            times = [min(a, b) for a, b in zip(times, pass_times, strict=True)]
    return {
        "actions": len(times),
        "succeeded": sum(ok for ok, _ in outcomes),
        "per_action_median_s": statistics.median(times),
        "per_action_mean_s": statistics.fmean(times),
        "robot_s": sum(robot for _, robot in outcomes),
    }


def _one_pass(conditions: int) -> tuple[list[float], list[tuple[bool, float]]]:
    """Each timed action's wall time and outcome (success, robot time), in order."""
    times: list[float] = []
    outcomes: list[tuple[bool, float]] = []
    for task_id in task_ids():
        task = get_task(task_id)
        scene = Scene(task)
        executor = MotionExecutor(scene)
        search = OracleSearch(task, MotionSandbox(task))
        for index in range(conditions):
            scene.reset(initial_condition(task, index).as_dict())
            executor.reset()
            plan = search.plan(executor.state(), [])
            for action in plan.actions:
                start = time.perf_counter()
                outcome = executor.execute(action.name, action.objects, action.params)
                times.append(time.perf_counter() - start)
                outcomes.append((outcome.success, outcome.robot_s))
    return times, outcomes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument("--conditions", type=int, default=2, help="initial conditions per task")
    parser.add_argument(
        "--passes", type=int, default=1, help="runs; each action counts its fastest"
    )
    args = parser.parse_args()
    result = run(args.conditions, args.passes)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>22}: {value}")


if __name__ == "__main__":
    main()
