"""Issue #30's figures, each a whole command as a user types it, printed as a ratio against its
baseline (the figure the issue measured before the work) and against its goal.

    python bench/figures.py [--rows oracle_sweep,paper_instant,...] [--trials 50] [--json]
                            [--code OTHER_CHECKOUT]

Rows (``--rows``, all by default; the paper-scale ones take minutes each):

- ``oracle_sweep``: the 1,200-trial oracle sweep with joblib (no views, no requests)
- ``paper_instant`` / ``paper_2s``: bench/paper.py against the instant and the 2 s server; the
  2 s row's ratio is to the instant one (latency hidden: at most 1.1x)
- ``tracking_1trial``: what tracking adds to a 1-trial oracle job (on minus off)
- ``mlflow_job_trial``: MLflow's cost per job and per trial (8 and 40 oracle trials at 8
  workers, answers from the warmed response cache, tracking on minus off)
- ``first_request``: from the command to the first request of a litellm model
  (bench/startup.py)
- ``motion``: bench/motion.py's median per action
- ``readme_defaults``: the README's first command (``planner=cl_short,cl_half`` over every
  task, with the defaults of the code timed: neither ``trial_workers`` nor the launcher set)
  against the 2 s server,
  over the same sweep with the tuned settings (``trial_workers=50 hydra/launcher=joblib``): at
  most 1.3x. Its baseline is what the old defaults (one trial, one job at a time) would wait
  at least: every query's 2 s in turn.

``--trials`` shrinks the paper-scale rows (their baselines are for 50: a smaller run prints
its figures but no ratio). ``--code`` runs another checkout's vlmplan instead (old vs new).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from vlmplan.user_cache import cache_home

ROOT = Path(__file__).resolve().parents[1]
PLANNERS = "ol,cl_full,cl_half,cl_short,cl_half_nws,cl_short_nws"

# What the issue measured before the work (or the figure that stands for it), and its goal;
# seconds unless named.
BASELINES: dict[str, tuple[float | str, float]] = {
    "oracle_sweep_s": (170.0, 170.0),
    "paper_instant_s": (514.0, 300.0),
    "paper_2s_over_instant": (1.02, 1.1),
    "tracking_adds_s": (3.3, 2.0),
    "mlflow_per_job_s": (2.9, 1.5),
    "mlflow_per_trial_s": (0.040, 0.050),
    "first_request_s": (8.7, 5.5),
    "motion_per_action_s": (0.0063, 0.0047),
    "readme_over_tuned": ("readme_serial_over_tuned", 1.3),  # old defaults: the waits in turn
}


def _env(code: Path | None) -> dict[str, str]:
    env = {**os.environ, "OPENAI_API_KEY": "sk-bench"}
    if code is not None:
        env["PYTHONPATH"] = str(code.resolve())
    return env


def _timed(args: list[str], cwd: Path, code: Path | None) -> float:
    """A whole command's wall time, in ``cwd``, its output kept beside it."""
    cwd.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with (cwd / "command.log").open("w") as log:
        subprocess.run(args, cwd=cwd, env=_env(code), check=True, stdout=log, stderr=log)
    return time.perf_counter() - start


def _vlmplan(*overrides: str) -> list[str]:
    return [sys.executable, "-m", "vlmplan", *overrides]


def oracle_sweep(tmp: Path, trials: int, code: Path | None) -> dict[str, float]:
    command = _vlmplan(
        "-m",
        "env=glob(*)",
        f"planner={PLANNERS}",
        "model=oracle",
        f"trials={trials}",
        "hydra/launcher=joblib",
    )
    return {"oracle_sweep_s": _timed(command, tmp / "oracle_sweep", code)}


def _paper(
    tmp: Path, trials: int, delay: float, code: Path | None, extra: tuple[str, ...] = ()
) -> dict:
    answers = cache_home() / "bench" / f"paper-answers-{trials}.json"  # made once: minutes
    answers.parent.mkdir(parents=True, exist_ok=True)
    args = [sys.executable, str(ROOT / "bench" / "paper.py"), f"--trials={trials}"]
    args += [f"--delay={delay}", f"--answers={answers}", f"--keep={tmp / f'paper-{delay}'}"]
    args += extra
    if code is not None:
        args.append(f"--code={code}")
    out = subprocess.run(args, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def paper(tmp: Path, trials: int, code: Path | None, delays: tuple[float, ...]) -> dict:
    out: dict[str, float] = {}
    for delay in delays:
        result = _paper(tmp, trials, delay, code)
        name = "paper_instant" if delay == 0 else "paper_2s"
        out[f"{name}_s"] = result["wall_s"]
        out[f"{name}_server_cpu_s"] = result["server_cpu_s"]
        out[f"{name}_sweep_cpu_s"] = result["sweep_cpu_s"]
        out[f"{name}_valid"] = result["valid"]
    return out


def readme_defaults(tmp: Path, trials: int, code: Path | None) -> dict[str, float]:
    """The README's first command with the defaults, then with the tuned settings, both
    against the 2 s server (bench/paper.py with the README's two planners)."""
    runs = {}
    for name, workers, launcher in (("readme", "default", "default"), ("tuned", "50", "joblib")):
        extra = ("--planners=cl_short,cl_half", f"--workers={workers}", f"--launcher={launcher}")
        runs[name] = _paper(tmp / name, trials, 2.0, code, extra)
    return {
        "readme_s": runs["readme"]["wall_s"],
        "readme_tuned_s": runs["tuned"]["wall_s"],
        "readme_over_tuned": runs["readme"]["wall_s"] / runs["tuned"]["wall_s"],
        "readme_serial_waits_s": runs["readme"]["serial_waits_s"],
        "readme_serial_over_tuned": runs["readme"]["serial_waits_s"] / runs["tuned"]["wall_s"],
    }


def tracking_1trial(tmp: Path, rounds: int, code: Path | None) -> dict[str, float]:
    """A 1-trial oracle job with tracking on and off, alternating, each in a fresh folder."""
    walls: dict[str, list[float]] = {"on": [], "off": []}
    for r in range(rounds):
        for name, extra in (("on", ()), ("off", ("tracking.enabled=false",))):
            command = _vlmplan("env=cube_easy", "model=oracle", "planner=ol", "trials=1", *extra)
            walls[name].append(_timed(command, tmp / f"one-{name}-{r}", code))
    on, off = statistics.median(walls["on"]), statistics.median(walls["off"])
    return {"tracking_on_s": on, "tracking_off_s": off, "tracking_adds_s": on - off}


def mlflow_job_trial(tmp: Path, rounds: int, code: Path | None) -> dict[str, float]:
    """8 and 40 oracle trials at 8 workers, on and off, answers from a warmed cache: the
    difference on minus off is a + b * trials (a per job, b per trial)."""
    cache = tmp / "warm-cache"

    def command(trials: int, *extra: str) -> list[str]:
        return _vlmplan(
            "env=cube_easy",
            "model=oracle",
            "planner=cl_full",
            f"trials={trials}",
            "trial_workers=8",
            f"cache.dir={cache}",
            *extra,
        )

    _timed(command(40, "tracking.enabled=false"), tmp / "warm", code)
    cost: dict[int, list[float]] = {8: [], 40: []}
    for r in range(rounds):
        for n in (8, 40):
            on = _timed(command(n), tmp / f"mlflow-{n}-on-{r}", code)
            off = _timed(command(n, "tracking.enabled=false"), tmp / f"mlflow-{n}-off-{r}", code)
            cost[n].append(on - off)
    c8, c40 = statistics.median(cost[8]), statistics.median(cost[40])
    per_trial = (c40 - c8) / 32
    return {"mlflow_per_job_s": c8 - 8 * per_trial, "mlflow_per_trial_s": per_trial}


def first_request(tmp: Path, rounds: int, code: Path | None) -> dict[str, float]:
    """bench/startup.py's median over ``rounds`` runs."""
    args = [sys.executable, str(ROOT / "bench" / "startup.py"), f"--rounds={rounds}"]
    args += ["--code", str(code or ROOT)]
    out = subprocess.run(args, check=True, capture_output=True, text=True, cwd=tmp.parent)
    median = json.loads(out.stdout.strip().splitlines()[-1])["median"]
    return {"first_request_s": median["first_request_s"], "first_job_wall_s": median["wall_s"]}


def motion(tmp: Path, code: Path | None) -> dict[str, float]:
    script = (code or ROOT) / "bench" / "motion.py"
    out = subprocess.run(
        [sys.executable, str(script), "--json"],
        check=True,
        capture_output=True,
        text=True,
        cwd=tmp,
        env=_env(code),
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    return {
        "motion_per_action_s": result["per_action_median_s"],
        "motion_robot_s": result["robot_s"],
    }


def ratios(figures: dict[str, float], trials: int) -> dict[str, dict[str, float]]:
    """Each figure with a baseline: measured / baseline and measured / goal (at most 1: met);
    the paper-scale ones only at the paper's 50 trials."""
    out = {}
    for name, (given, goal) in BASELINES.items():
        paper_scale = name.startswith(("paper_", "oracle_", "readme_"))
        if name not in figures or (paper_scale and trials != 50):
            continue
        value = figures[name]
        baseline = figures[given] if isinstance(given, str) else given
        out[name] = {
            "measured": value,
            "baseline": baseline,
            "goal": goal,
            "vs_baseline": value / baseline,
            "vs_goal": value / goal,
            "met": value <= goal,
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", default="all", help="comma-separated rows (default: all)")
    parser.add_argument("--trials", type=int, default=50, help="per job of the paper-scale rows")
    parser.add_argument("--rounds", type=int, default=3, help="repeats of the short commands")
    parser.add_argument("--code", type=Path, help="time another checkout's vlmplan")
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    args = parser.parse_args()
    rows: dict[str, Callable[[Path], dict]] = {
        "oracle_sweep": lambda t: oracle_sweep(t, args.trials, args.code),
        "paper_instant": lambda t: paper(t, args.trials, args.code, (0.0,)),
        "paper_2s": lambda t: paper(t, args.trials, args.code, (2.0,)),
        "tracking_1trial": lambda t: tracking_1trial(t, args.rounds, args.code),
        "mlflow_job_trial": lambda t: mlflow_job_trial(t, args.rounds, args.code),
        "first_request": lambda t: first_request(t, args.rounds, args.code),
        "motion": lambda t: motion(t, args.code),
        "readme_defaults": lambda t: readme_defaults(t, args.trials, args.code),
    }
    chosen = list(rows) if args.rows == "all" else args.rows.split(",")
    figures: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="vlmplan-figures-") as tmp_name:
        for name in chosen:
            figures.update(rows[name](Path(tmp_name) / name))
    if "paper_instant_s" in figures and "paper_2s_s" in figures:
        figures["paper_2s_over_instant"] = figures["paper_2s_s"] / figures["paper_instant_s"]
    result = {"figures": figures, "ratios": ratios(figures, args.trials)}
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
