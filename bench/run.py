"""The performance benchmark: one JSON line with the figures of docs/performance.md.

    python bench/run.py --json [--quick]

- motion_per_action_median_s: bench/motion.py's median (feasible pick/place on every task)
- render_pair_s: median time to render and encode the front and top views (640 x 480)
- startup_s: from the command to the first trial (python -m vlmplan ..., minus that trial)
- trial_wall_median_s: per planner preset, the median wall time of an oracle trial (cube_easy)
- mlflow_records_per_s: trial runs (params, metrics, tags and trial.json) logged per second
- latency_speedup: 16 trials against a local server that answers after 2 s, trial_workers=16
  against trial_workers=1 (the wall times and their ratio)
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PLANNERS = ("ol", "cl_full", "cl_half", "cl_short", "cl_half_nws", "cl_short_nws")


def render_pair(repeats: int) -> float:
    from vlmplan.render import SceneRenderer
    from vlmplan.tasks import get_task
    from vlmplan.tasks.sampling import initial_condition
    from vlmplan.tasks.scene import Scene

    task = get_task("ycb_medium")
    scene = Scene(task)
    scene.reset(initial_condition(task, 0).as_dict())
    renderer = SceneRenderer(scene.model, 640, 480)
    renderer.views(scene.data)  # the first frame after creating a context is slower
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        renderer.views(scene.data)
        times.append(time.perf_counter() - start)
    renderer.close()
    return statistics.median(times)


def startup(tmp: Path) -> float:
    start = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "vlmplan",
            "env=cube_easy",
            "model=oracle",
            "planner=ol",
            "trials=1",
            "tracking.enabled=false",
            f"hydra.run.dir={tmp / 'startup'}",
        ],
        cwd=tmp,
        check=True,
        capture_output=True,
    )
    total = time.perf_counter() - start
    trial = json.loads((tmp / "startup" / "trials" / "00" / "trial.json").read_text())
    return total - trial["wall_s"]


def trial_walls(trials: int) -> dict[str, float]:
    from omegaconf import OmegaConf

    from vlmplan.models.oracle import OracleModel
    from vlmplan.planning.loop import PlannerSpec, TrialRunner
    from vlmplan.tasks import get_task

    task = get_task("cube_easy")
    out = {}
    for name in PLANNERS:
        p = OmegaConf.load(ROOT / "conf" / "planner" / f"{name}.yaml")
        runner = TrialRunner(
            task,
            OracleModel({"id": "oracle"}),
            PlannerSpec.resolve(name, p.kind, p.horizon, p.warm_start, task.k),
        )
        out[name] = statistics.median(runner.run(i)[0].wall_s for i in range(trials))
    return out


def mlflow_rate(tmp: Path, records: int) -> float:
    from tests.conftest import compose_config
    from vlmplan.models.oracle import OracleModel
    from vlmplan.planning.loop import PlannerSpec, TrialRunner
    from vlmplan.scenario import scenario_of
    from vlmplan.tasks import get_task
    from vlmplan.tracking import Tracker

    cfg = compose_config(
        [f"tracking.uri=sqlite:///{tmp / 'bench.db'}", "model=oracle", "planner=ol"]
    )
    task = get_task("cube_easy")
    record, images = TrialRunner(
        task,
        OracleModel({"id": "oracle"}),
        PlannerSpec.resolve("ol", "open_loop", "full", False, task.k),
    ).run(0)
    tracker = Tracker(
        cfg,
        scenario_of(cfg),
        {"model_string": "bench", "endpoint": "none"},
        {"horizon": None, "warm_start": False, "budget": 1},
    )
    tracker.start_scenario()
    start = time.perf_counter()
    for _ in range(records):
        tracker.log_trial(record, images)
    return records / (time.perf_counter() - start)


def latency_speedup(trials: int, delay: float) -> dict[str, float]:
    """Trials of an API model that answers after ``delay`` seconds, one at a time and all at
    once. The server answers each trial's query with the oracle's plan for that trial."""
    from tests.conftest import compose_config
    from tests.fakeserver import FakeServer, completion
    from vlmplan.models.llm import import_litellm
    from vlmplan.models.oracle import OracleModel
    from vlmplan.planning.loop import PlannerSpec, TrialRunner
    from vlmplan.run import run_scenario
    from vlmplan.tasks import get_task

    task = get_task("cube_easy")
    runner = TrialRunner(
        task,
        OracleModel({"id": "oracle"}),
        PlannerSpec.resolve("ol", "open_loop", "full", False, task.k),
    )
    answers = {}  # the state text of each initial condition -> the plan to answer with
    for i in range(trials):
        record = runner.run(i)[0]
        answers[record.queries[0].state] = record.queries[0].response

    def respond(body, n):
        content = body["messages"][0]["content"]
        text = content if isinstance(content, str) else content[0]["text"]
        plan = next(response for state, response in answers.items() if state in text)
        return 200, completion(plan), delay

    import_litellm()  # once per process (about 3 s), not part of either timing
    out = {}
    with FakeServer(respond) as server, tempfile.TemporaryDirectory() as tmp:
        for workers in (1, trials):
            cfg = compose_config(
                [
                    "model=litellm",
                    "model.name=openai/bench",
                    f"model.api_base={server.url}/v1",
                    "model.images=false",
                    "planner=ol",
                    f"trials={trials}",
                    f"trial_workers={workers}",
                    "tracking.enabled=false",
                    "cache.enabled=false",
                    f"cache.dir={tmp}/w{workers}",  # nor the first answers of the other run
                ]
            )
            start = time.perf_counter()
            result = run_scenario(cfg, Path(tmp) / f"w{workers}")
            out[f"workers_{workers}_s"] = time.perf_counter() - start
            assert result.metrics.n_valid == trials
    out["speedup"] = out["workers_1_s"] / out[f"workers_{trials}_s"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument("--quick", action="store_true", help="fewer repeats (a smoke test)")
    args = parser.parse_args()
    from bench.motion import run as motion

    quick = args.quick
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        result = {
            "motion_per_action_median_s": motion(1)["per_action_median_s"] if not quick else None,
            "render_pair_s": render_pair(3 if quick else 10),
            "startup_s": startup(tmp),
            "trial_wall_median_s": trial_walls(1 if quick else 3),
            "mlflow_records_per_s": mlflow_rate(tmp, 3 if quick else 20),
            "latency_speedup": latency_speedup(4 if quick else 16, 0.5 if quick else 2.0),
        }
    if args.json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
