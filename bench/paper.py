"""The paper-scale dry run: 1,200 trials (4 tasks x 6 planners x 50) of a model behind an API,
against a local server that answers every request after 2 s (bench/apiserver.py), with the
settings docs/performance.md recommends. Prints one JSON line.

    python bench/paper.py [--trials 50] [--delay 2] [--workers 50] [--launcher joblib]
                          [--planners ol,...] [--answers FILE] [--code CHECKOUT] [OVERRIDE ...]

The answers are the oracle's (made in-process first, not timed), so the trials take the paths
a planner that answers well would; images are on (views rendered and sent with every query).
The answer server runs in this process: its CPU time (``server_cpu_s``, parsing the requests'
JSON and their images) is reported apart from the sweep's (``sweep_cpu_s``), and it shares the
machine's cores with the sweep. ``--code`` times another checkout's vlmplan (old against new);
OVERRIDEs are added to the command (``cache.views_mb=0``, say).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PLANNERS = "ol,cl_full,cl_half,cl_short,cl_half_nws,cl_short_nws"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=50)
    parser.add_argument("--delay", type=float, default=2.0)
    parser.add_argument(
        "--workers", default="50", help="trial_workers (a number, auto, or default: not set)"
    )
    parser.add_argument(
        "--launcher", default="joblib", help="hydra/launcher (basic: one process; default: not set)"
    )
    parser.add_argument("--planners", default=PLANNERS, help="the sweep's planners")
    parser.add_argument("--answers", type=Path, help="an answers file made before (else made)")
    parser.add_argument("--keep", type=Path, help="run in this directory and keep it")
    parser.add_argument("--code", type=Path, help="another checkout's vlmplan to time")
    parser.add_argument("overrides", nargs="*", help="more overrides for the command")
    args = parser.parse_args()

    from bench.apiserver import AnswerServer, make_answers
    from vlmplan.tasks import task_ids

    tasks = list(task_ids())
    if args.answers and args.answers.exists():
        answers = json.loads(args.answers.read_text(encoding="utf-8"))
    else:
        answers = make_answers(tasks, PLANNERS.split(","), args.trials)
        if args.answers:
            args.answers.write_text(json.dumps(answers), encoding="utf-8")
    work = args.keep or Path(tempfile.mkdtemp(prefix="vlmplan-paper-"))
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    with AnswerServer(answers, args.delay) as server:
        command = [
            sys.executable,
            "-m",
            "vlmplan",
            "-m",
            "env=glob(*)",
            f"planner={args.planners}",
            "model=litellm",
            "model.name=openai/x",
            f"model.api_base={server.url}/v1",
            f"trials={args.trials}",
            *([] if args.workers == "default" else [f"trial_workers={args.workers}"]),
            *([] if args.launcher == "default" else [f"hydra/launcher={args.launcher}"]),
            f"cache.dir={work / 'cache'}",
            f"hydra.sweep.dir={work / 'multirun'}",
            *args.overrides,
        ]
        env = {**os.environ, "OPENAI_API_KEY": "sk-bench"}
        if args.code:
            env["PYTHONPATH"] = str(args.code.resolve())
        start, cpu, children = time.perf_counter(), time.process_time(), _children_cpu()
        subprocess.run(
            command,
            cwd=work,
            check=True,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=(work / "sweep.log").open("w"),
        )
        wall = time.perf_counter() - start
        server_cpu, sweep_cpu = time.process_time() - cpu, _children_cpu() - children
        requests, unknown = server.requests, server.unknown
    records = [
        json.loads(p.read_text(encoding="utf-8"))
        for p in sorted((work / "multirun").glob("*/trials/*/trial.json"))
    ]
    queries = sum(len(r["queries"]) for r in records)
    model_s = sum(r["model_s"] for r in records)
    busy_s = sum(r["wall_s"] - r["model_s"] for r in records)
    print(
        json.dumps(
            {
                "wall_s": wall,
                "sweep_cpu_s": sweep_cpu,
                "server_cpu_s": server_cpu,
                "trials": len(records),
                "valid": sum(r["valid"] for r in records),
                "task_completed": sum(r["metrics"]["task_completed"] for r in records),
                "queries": queries,
                "requests_to_server": requests,
                "unknown_prompts": unknown,
                "model_wait_s_sum": model_s,
                "trial_other_s_sum": busy_s,
                "trial_wall_median_s": statistics.median(r["wall_s"] for r in records),
                "render_s_sum": sum(r["render_s"] for r in records),
                "motion_s_sum": sum(r["motion_s"] for r in records),
                # One trial at a time, the waits alone would take this long (a lower bound).
                "serial_waits_s": queries * args.delay,
                "dir": str(work),
            }
        )
    )


def _children_cpu() -> float:
    times = os.times()
    return times.children_user + times.children_system


if __name__ == "__main__":
    main()
