"""Motion benchmark: feasible pick/place sequences on every task, timed per action.

    python bench/motion.py --json [--conditions 2]

The sequences are the oracle's plans (found on a scratch scene, not timed), executed on the
live scene: every timed action is one the motion planner accepts. Prints one JSON line with
actions, succeeded, per_action_median_s, per_action_mean_s and robot_s (the executed
trajectories' total duration).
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
from vlmplan.tasks import get_task, task_ids  # noqa: E402
from vlmplan.tasks.sampling import initial_condition  # noqa: E402
from vlmplan.tasks.scene import Scene  # noqa: E402


def run(conditions: int = 2) -> dict:
    times: list[float] = []
    succeeded = 0
    robot_s = 0.0
    for task_id in task_ids():
        task = get_task(task_id)
        scene = Scene(task)
        executor = MotionExecutor(scene)
        search = OracleSearch(task)
        for index in range(conditions):
            scene.reset(initial_condition(task, index).as_dict())
            executor.reset()
            plan = search.plan(executor, [])
            for action in plan.actions:
                start = time.perf_counter()
                outcome = executor.execute(action.name, action.objects, action.params)
                times.append(time.perf_counter() - start)
                succeeded += outcome.success
                robot_s += outcome.robot_s
    return {
        "actions": len(times),
        "succeeded": succeeded,
        "per_action_median_s": statistics.median(times),
        "per_action_mean_s": statistics.fmean(times),
        "robot_s": robot_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument("--conditions", type=int, default=2, help="initial conditions per task")
    args = parser.parse_args()
    result = run(args.conditions)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>22}: {value}")


if __name__ == "__main__":
    main()
