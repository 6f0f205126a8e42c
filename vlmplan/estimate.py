"""What a sweep will cost and take, before it spends: ``python -m vlmplan -m ... estimate=true``.

Each job computes its own figures and sends nothing (docs/sweeps.md, "Before spending"):

- **trials**: those a run would do now, less the ones recorded and valid (resume-aware);
- **queries** per trial: the worst case is the planner's budget; the expected number is the
  recorded mean of the same scenario, else the budget (with a note);
- **prompt tokens**: the recorded usage of the same scenario (and, for the first query, of its
  task and model's OL trials), else counted from the real prompt text of each initial condition
  and the views as a trial sends them, with litellm's token counter (which applies the
  provider's image rule);
- **completion tokens**: the recorded mean, else ``max_tokens`` (the worst case);
- **cost**: ``model.price_per_mtok``, else litellm's price table; 0 for a local endpoint
  (``model.api_base``) as the records count it;
- **time**: at ``trial_workers`` as the job resolves it (``resolved_trial_workers``), from
  the recorded latency of the endpoint, else :data:`LATENCY_ASSUMED_S`.

Every planner's first query is the OL answer of its initial condition, asked once per task x
model x initial condition (``vlmplan/planning/pairing.py``): one already in the first-answer
store costs nothing, and in a sweep each is counted once over the jobs. In a multirun each job
writes its figures into ``<sweep dir>/.vlmplan-estimate/``; the Hydra callback
:class:`SweepTotal` (added by ``python -m vlmplan`` when an estimate is asked for) adds them up
when the sweep ends, with the sweep's duration under its launcher, prints them and writes
``estimate.out``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import shutil
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from vlmplan.config import auto_in_flight, resolved_trial_workers
from vlmplan.estimate_inputs import History, PromptCounter, is_litellm, price_per_token
from vlmplan.lanes import launcher_lanes
from vlmplan.planners import build_planner
from vlmplan.scenario import scenario_of
from vlmplan.tasks import get_task

log = logging.getLogger(__name__)

LATENCY_ASSUMED_S = 5.0  # a request to an endpoint with no recorded latency (a model's service)
COMPUTE_ASSUMED_S = 1.0  # a trial's own time per query (motion, views, record) where none is
STARTUP_ASSUMED_S = 4.0  # a job's start: imports, the store, the scene (docs/performance.md)
COMPUTE_SLOTS_N = 2  # trials of a process computing at once (vlmplan/planning/ask.py)
FOLDER = ".vlmplan-estimate"  # under the sweep's folder: one JSON file per job
CALLBACK = "++hydra.callbacks.vlmplan_estimate._target_=vlmplan.estimate.SweepTotal"


def wanted(cfg: DictConfig) -> bool:
    """Whether the config asks for an estimate (``estimate=true`` or ``estimate.out=FILE``)."""
    estimate = cfg.get("estimate")
    return bool(estimate is not None and (estimate.enabled or estimate.out))


@dataclass
class Figures:
    """One column of an estimate: a job's or a sweep's trials, queries sent, tokens, USD, time."""

    trials: int = 0
    queries: float = 0.0
    prompt_tokens: float = 0.0
    completion_tokens: float = 0.0
    usd: float = 0.0
    wall_s: float = 0.0

    def plus(self, other: Figures, times: float = 1.0) -> Figures:
        """These figures plus ``times`` x ``other`` (the trials and the time are not added)."""
        return dataclasses.replace(
            self,
            queries=self.queries + times * other.queries,
            prompt_tokens=self.prompt_tokens + times * other.prompt_tokens,
            completion_tokens=self.completion_tokens + times * other.completion_tokens,
            usd=self.usd + times * other.usd,
        )

    def as_dict(self) -> dict[str, float | int]:
        return {
            "trials": int(self.trials),
            "queries": int(round(self.queries)),
            "prompt_tokens": int(round(self.prompt_tokens)),
            "completion_tokens": int(round(self.completion_tokens)),
            "usd": round(self.usd, 6),
            "wall_s": round(self.wall_s, 1),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Figures:
        return cls(**{f.name: data[f.name] for f in dataclasses.fields(cls)})


def queries(n: float, prompt: float, completion: float, prices: tuple[float, float]) -> Figures:
    """``n`` queries of ``prompt`` and ``completion`` tokens each, at ``prices`` per token."""
    return Figures(
        queries=n,
        prompt_tokens=n * prompt,
        completion_tokens=n * completion,
        usd=n * (prompt * prices[0] + completion * prices[1]),
    )


@dataclass
class JobEstimate:
    """One job's figures, with the first queries it would ask (by first-answer key: a sweep
    counts each once) and what one of its trials takes."""

    label: str
    expected: Figures
    worst: Figures
    first_answers: dict[str, tuple[Figures, Figures]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    # the job's time that waiting for one first answer takes (expected, worst): saved where an
    # earlier job of the sweep asked it (one job after another)
    first_wait_s: tuple[float, float] = (0.0, 0.0)

    def to_dict(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "expected": self.expected.as_dict(),
            "worst": self.worst.as_dict(),
            "first_answers": {
                k: [e.as_dict(), w.as_dict()] for k, (e, w) in self.first_answers.items()
            },
            "notes": self.notes,
            "first_wait_s": list(self.first_wait_s),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> JobEstimate:
        firsts = {
            k: (Figures.from_dict(e), Figures.from_dict(w))
            for k, (e, w) in data["first_answers"].items()
        }
        return cls(
            data["label"],
            Figures.from_dict(data["expected"]),
            Figures.from_dict(data["worst"]),
            firsts,
            list(data["notes"]),
            (float(data["first_wait_s"][0]), float(data["first_wait_s"][1])),
        )


@dataclass(frozen=True)
class PerQuery:
    """The tokens of a first query and of each later one, expected and worst."""

    first: tuple[float, float]  # expected (prompt, completion)
    first_worst: tuple[float, float]
    rest: tuple[float, float]
    rest_worst: tuple[float, float]


def per_query(cfg: DictConfig, history: History, counter: PromptCounter, index: int) -> PerQuery:
    """Tokens per query for initial condition ``index``: recorded where they are, else counted
    (a model that is not litellm's sends no tokens it can count: 0)."""
    max_tokens = float(cfg.model.get("max_tokens", 0) or 0)
    counted = counter.counts(index)
    first_p = history.first_prompt if history.first_prompt is not None else counted[0]
    first_c = history.first_completion if history.first_completion is not None else max_tokens
    rest_p = history.rest_prompt if history.rest_prompt is not None else counted[1]
    rest_c = history.completion if history.completion is not None else max_tokens
    worst_c = max(max_tokens, history.completion_max)
    return PerQuery(
        (first_p, first_c),
        (max(counted[0], history.first_prompt_max), worst_c),
        (rest_p, rest_c),
        (max(counted[2], history.prompt_max), worst_c),
    )


def estimate_job(cfg: DictConfig) -> JobEstimate:
    """The figures of the job ``cfg`` would run now; nothing is sent, nothing is written."""
    task = get_task(cfg.env.id)
    planner = build_planner(cfg.planner)
    budget = planner.resolve(task.k).budget
    scenario = scenario_of(cfg)
    history = History.read(cfg, scenario)
    todo = [i for i in range(cfg.trials) if cfg.rerun or i not in history.done]
    prices, price_note = price_per_token(cfg.model)
    counter = PromptCounter.for_job(cfg, task, planner, scenario, todo)
    job = JobEstimate(scenario.label, Figures(trials=len(todo)), Figures(trials=len(todo)))
    job.notes = [*history.notes, *([price_note] if price_note else []), *counter.notes]
    expected_q = history.queries if history.queries is not None else float(budget)
    if history.queries is None and todo:
        job.notes.append(f"no recorded trial: expected queries per trial = the budget, {budget}")
    if history.latency is None and is_litellm(cfg.model) and todo:
        job.notes.append(
            f"no recorded latency of the endpoint: assumed {LATENCY_ASSUMED_S:g} s a request"
        )
    stored = 0
    try:
        for index in todo:
            tokens = per_query(cfg, history, counter, index)
            key = counter.first_answer_key(index)
            if counter.answered(key):  # asked before: every planner reuses it
                stored += 1
            else:
                first = queries(1, *tokens.first, prices), queries(1, *tokens.first_worst, prices)
                job.expected, job.worst = job.expected.plus(first[0]), job.worst.plus(first[1])
                job.first_answers[key] = first
            job.expected = job.expected.plus(queries(expected_q - 1, *tokens.rest, prices))
            job.worst = job.worst.plus(queries(budget - 1, *tokens.rest_worst, prices))
    finally:
        counter.close()
    if stored:
        job.notes.append(f"{stored} first answer(s) already in the first-answer store: not sent")
    n = max(1, len(todo))
    workers = min(resolved_trial_workers(cfg), auto_in_flight(cfg) or n, n)
    job.first_wait_s = (latency_s(cfg, history) / workers, latency_s(cfg, history, True) / workers)
    job.expected.wall_s = job_wall(cfg, history, job.expected.queries / n, expected_q, len(todo))
    job.worst.wall_s = job_wall(cfg, history, job.worst.queries / n, budget, len(todo), worst=True)
    return job


def job_wall(
    cfg: DictConfig,
    history: History,
    sent: float,
    trial_queries: float,
    trials: int,
    worst: bool = False,
) -> float:
    """A job's duration: its start, then ``trials`` trials on ``trial_workers`` threads (their
    requests at most ``auto_in_flight`` at once), each waiting for the ``sent`` requests it
    sends (the recorded latency of the endpoint, else :data:`LATENCY_ASSUMED_S`; none for a
    model that sends none) and computing for each of its ``trial_queries`` queries in one of
    the process's compute slots."""
    if trials == 0:
        return 0.0
    latency = latency_s(cfg, history, worst)
    compute = history.compute_per_query
    if compute is None:
        compute = COMPUTE_ASSUMED_S
    trial_s = sent * latency + trial_queries * compute
    workers = min(resolved_trial_workers(cfg), trials)
    in_flight = min(auto_in_flight(cfg) or workers, workers)
    return STARTUP_ASSUMED_S + max(
        trials * trial_s / workers,
        trials * sent * latency / in_flight,  # the job's requests in flight (auto_in_flight)
        trials * trial_queries * compute / COMPUTE_SLOTS_N,
    )


def trial_worst_usd(cfg: DictConfig) -> Callable[[int], float]:
    """The most a trial of ``cfg`` on an initial condition may cost: its budget of queries,
    each at the worst prompt tokens and ``max_tokens`` (the spend cap's reservation)."""
    prices, _ = price_per_token(cfg.model)
    if prices == (0.0, 0.0):
        return lambda index: 0.0
    task = get_task(cfg.env.id)
    planner = build_planner(cfg.planner)
    budget = planner.resolve(task.k).budget
    scenario = scenario_of(cfg)
    history = History.read(cfg, scenario)
    counter = PromptCounter.for_job(cfg, task, planner, scenario, [0])
    lock = threading.Lock()  # the counter's scene is one, the job's trial threads many

    def worst(index: int) -> float:
        with lock:
            tokens = per_query(cfg, history, counter, index)
        first = queries(1, *tokens.first_worst, prices)
        return first.usd + queries(budget - 1, *tokens.rest_worst, prices).usd

    return worst


def latency_s(cfg: DictConfig, history: History, worst: bool = False) -> float:
    """Seconds a request takes: recorded at the endpoint, else :data:`LATENCY_ASSUMED_S`
    (0 for a model that sends none)."""
    latency = history.latency_max if worst else history.latency
    if latency is None:
        return LATENCY_ASSUMED_S if is_litellm(cfg.model) else 0.0
    return latency


# -- a sweep's total ---------------------------------------------------------------------------
def total(jobs: list[JobEstimate], lanes: int) -> tuple[Figures, Figures]:
    """The sweep's expected and worst figures: the jobs' sums with each first answer counted
    once, and the time of the jobs run ``lanes`` at a time (in order, each on the lane that
    frees first)."""
    expected, worst = Figures(), Figures()
    seen: set[str] = set()
    walls: list[list[float]] = []
    for job in jobs:
        expected = expected.plus(job.expected)
        worst = worst.plus(job.worst)
        expected.trials += job.expected.trials
        worst.trials += job.worst.trials
        wall = [job.expected.wall_s, job.worst.wall_s]
        for key, (first_e, first_w) in job.first_answers.items():
            if key in seen:  # asked by an earlier job of the sweep: shared, not sent again
                expected, worst = expected.plus(first_e, -1), worst.plus(first_w, -1)
                if lanes == 1:  # and already answered when this job starts
                    wall = [w - saved for w, saved in zip(wall, job.first_wait_s, strict=True)]
            seen.add(key)
        walls.append(wall)
    expected.wall_s = makespan([w[0] for w in walls], lanes)
    worst.wall_s = makespan([w[1] for w in walls], lanes)
    return expected, worst


def makespan(durations: list[float], lanes: int) -> float:
    """How long jobs of these durations take, ``lanes`` at a time, dispatched in order."""
    free = [0.0] * max(1, min(lanes, len(durations) or 1))
    for duration in durations:
        free[free.index(min(free))] += duration
    return max(free)


def report(jobs: list[JobEstimate], lanes: int, how: str) -> tuple[str, dict[str, Any]]:
    """The printed table and the JSON of ``estimate.out`` (``interfaces.md``)."""
    expected, worst = total(jobs, lanes)
    rows = [(j.label, j.expected, j.worst) for j in jobs] + [("TOTAL", expected, worst)]
    width = max(len(label) for label, _, _ in rows)
    lines = [
        "estimate (nothing was sent): expected / worst case",
        f"{'job':<{width}} {'trials':>6} {'queries':>15} {'prompt tokens':>21} "
        f"{'completion tok':>19} {'USD':>19} {'time':>15}",
    ]
    for label, e, w in rows:
        lines.append(
            f"{label:<{width}} {e.trials:>6} {_pair(e.queries, w.queries, 0):>15} "
            f"{_pair(e.prompt_tokens, w.prompt_tokens, 0):>21} "
            f"{_pair(e.completion_tokens, w.completion_tokens, 0):>19} "
            f"{_pair(e.usd, w.usd, 4):>19} {_duration(e.wall_s)} / {_duration(w.wall_s)}"
        )
    lines.append(f"the total's time: {how}; each first answer counted once over the jobs")
    notes = sorted({f"{j.label}: {n}" for j in jobs for n in j.notes})
    lines += [f"note: {n}" for n in notes]
    data = {
        "total": {"expected": expected.as_dict(), "worst": worst.as_dict()},
        "jobs": [
            {"label": j.label, "expected": j.expected.as_dict(), "worst": j.worst.as_dict()}
            for j in jobs
        ],
    }
    return "\n".join(lines), data


def _pair(expected: float, worst: float, digits: int) -> str:
    return f"{expected:,.{digits}f}/{worst:,.{digits}f}"


def _duration(seconds: float) -> str:
    minutes, s = divmod(int(math.ceil(seconds)), 60)
    hours, m = divmod(minutes, 60)
    return f"{hours}h{m:02d}m{s:02d}s" if hours else f"{m}m{s:02d}s"


def publish(jobs: list[JobEstimate], lanes: int, how: str, out: str | None) -> None:
    """Print the estimate and write ``estimate.out`` where it is set."""
    text, data = report(jobs, lanes, how)
    print(text)
    if out:
        path = Path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
        print(f"estimate written to {path}")


# -- the command's two ends ---------------------------------------------------------------------
def run_estimate(cfg: DictConfig) -> None:
    """A job's part: its own figures; a single job prints them, a sweep's job files them for
    :class:`SweepTotal` (and prints its line)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    job = estimate_job(cfg)
    hydra_cfg = HydraConfig.get() if HydraConfig.initialized() else None
    if hydra_cfg is None or hydra_cfg.mode != RunMode.MULTIRUN:
        publish([job], 1, "one job", cfg.estimate.out)
        return
    folder = Path(hydra_cfg.sweep.dir) / FOLDER
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{int(hydra_cfg.job.num):05d}.json"
    path.write_text(json.dumps(job.to_dict()), encoding="utf-8")
    e, w = job.expected, job.worst
    print(
        f"{job.label}: {e.trials} trials, {_pair(e.queries, w.queries, 0)} queries, "
        f"{_pair(e.usd, w.usd, 4)} USD (expected/worst); the sweep's total follows at its end"
    )


def read_jobs(sweep_dir: Path) -> list[JobEstimate]:
    """The figures a sweep's jobs filed, in job order."""
    folder = sweep_dir / FOLDER
    return [
        JobEstimate.from_dict(json.loads(p.read_text(encoding="utf-8")))
        for p in sorted(folder.glob("*.json"))
    ]


try:
    from hydra.experimental.callback import Callback
except ImportError:  # pragma: no cover - Hydra < 1.1
    Callback = object  # type: ignore[misc,assignment]


class SweepTotal(Callback):  # type: ignore[misc]
    """Hydra's ``on_multirun_end``, in the process that launched the sweep: the total of the
    figures its jobs filed, the time under its launcher, printed and written."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        """Before the jobs: an earlier estimate's files in the same sweep folder go, so the
        total is this command's jobs alone."""
        if wanted(config):
            shutil.rmtree(Path(str(config.hydra.sweep.dir)) / FOLDER, ignore_errors=True)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        if not wanted(config):
            return
        jobs = read_jobs(Path(str(config.hydra.sweep.dir)))
        lanes, how = launcher_lanes(config.hydra)
        publish(jobs, lanes, how, config.estimate.out)
