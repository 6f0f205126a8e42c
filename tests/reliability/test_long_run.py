"""Memory stays flat over a 200-trial run: renderers, MuJoCo data and model clients are reused
or released. Four scenarios of 50 trials in one process, as a sweep's jobs run under Hydra's
basic launcher: two tasks, each visited twice, through the litellm client against a local
server, with MLflow records.

Each task's first scenario loads what a task needs once per process (its compiled model, the
kinematic chain, a renderer: a few hundred MB); after that nothing may grow, neither from trial
to trial nor when a task comes round again."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import compose_config
from tests.fakeserver import FakeServer, completion
from vlmplan.run import run_scenario
from vlmplan.tasks import get_task, task_ids

ROOT = Path(__file__).resolve().parents[2]
TASK_IDS = tuple(task_ids())
SCENARIOS = ("cube_easy", "ycb_hard", "cube_easy", "ycb_hard")


def rss_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def plan_for(body: dict, n: int):
    """Pick the first object the prompt's state names, and place it at the table's centre."""
    content = body["messages"][-1]["content"]
    text = content if isinstance(content, str) else content[0]["text"]
    for task_id in TASK_IDS:
        for obj in get_task(task_id).object_names:
            if re.search(rf"\b{obj}\b", text):
                actions = [
                    f"pick(['{obj}'], {{}})",
                    f"place(['{obj}'], {{'x': 0.0, 'y': 0.0, 'theta': 0.0}})",
                ]
                return 200, completion(json.dumps({"Reasoning": "", "Full Plan": actions}))
    return 200, completion('{"Full Plan": []}')


def run_200_trials(tmp_path) -> list[float]:
    samples: list[float] = []
    with FakeServer(plan_for, keep_requests=False) as server:
        for task_id in SCENARIOS:
            cfg = compose_config(
                [f"env={task_id}", "model=litellm", "model.name=openai/test-model",
                 f"model.api_base={server.url}/v1", "planner=ol", "trials=50", "rerun=true",
                 "trial_workers=1",  # one runner: what grows per trial, not threads warming up
                 f"tracking.uri=sqlite:///{tmp_path / 'mlflow.db'}", f"cache.dir={tmp_path / 'cache'}"]
            )  # fmt: skip
            run_scenario(cfg, tmp_path / task_id, on_trial=lambda r, i: samples.append(rss_mb()))
    return samples


@pytest.mark.slow
def test_memory_stays_flat_over_200_trials(tmp_path):
    # In a process of its own, as a sweep's job runs: what the other tests left in this one
    # (a few GB, fragmented) is not the pipeline's memory.
    code = (
        "import json, sys; from pathlib import Path; "
        "from tests.reliability.test_long_run import run_200_trials; "
        "print(json.dumps(run_200_trials(Path(sys.argv[1]))))"
    )
    run = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=1500,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    samples = json.loads(run.stdout.strip().splitlines()[-1])
    assert len(samples) == 200
    print("RSS (MB) every 10 trials:", [round(s) for s in samples[::10]])
    for start in range(0, 200, 50):  # within a scenario: nothing grows per trial
        scenario = samples[start : start + 50]
        assert scenario[-1] - scenario[5] < 15, (start, scenario[5], scenario[-1])
    assert samples[-1] - samples[99] < 15  # the tasks again: nothing new is kept
