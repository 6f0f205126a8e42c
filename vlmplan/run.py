"""Run one scenario (task x model) with one planner: every trial, its records, the metrics."""

from __future__ import annotations

import json
import logging
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from omegaconf import DictConfig

from vlmplan.metrics import ScenarioMetrics, scenario_metrics
from vlmplan.models import build_model
from vlmplan.models.base import PlannerModel
from vlmplan.planning.loop import PlannerSpec, TrialRunner
from vlmplan.records import TrialRecord, write_atomic
from vlmplan.tasks import get_task

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ScenarioResult:
    records: tuple[TrialRecord, ...]
    metrics: ScenarioMetrics
    out_dir: Path


def planner_spec(cfg: DictConfig, k: int) -> PlannerSpec:
    p = cfg.planner
    return PlannerSpec.resolve(p.id, p.kind, p.horizon, p.warm_start, k)


def prepare_model(cfg: DictConfig) -> PlannerModel:
    """Build the model and check it can run: before any trial (a missing key fails here)."""
    model = build_model(cfg.model, cfg.cache.dir if cfg.cache.enabled else None)
    model.check_ready()
    return model


def run_scenario(
    cfg: DictConfig, out_dir: Path, model: PlannerModel | None = None, on_trial=None
) -> ScenarioResult:
    task = get_task(cfg.env.id)
    model = model or prepare_model(cfg)
    spec = planner_spec(cfg, task.k)
    local = threading.local()
    runners: list[TrialRunner] = []
    lock = threading.Lock()

    def runner() -> TrialRunner:
        if not hasattr(local, "runner"):
            local.runner = TrialRunner(
                task, model, spec, cfg.render.width, cfg.render.height, cfg.max_plan_actions
            )
            with lock:
                runners.append(local.runner)
        return local.runner

    def one(index: int) -> TrialRecord:
        record, images = runner().run(index)
        trial_dir = out_dir / "trials" / f"{index:02d}"
        record.write(trial_dir / "trial.json")
        if cfg.record.images:
            for name, png in images.items():
                write_atomic(trial_dir / name, png)
        if on_trial is not None:
            on_trial(record, images)
        return record

    indices = list(range(cfg.trials))
    try:
        if cfg.trial_workers > 1:
            with ThreadPoolExecutor(
                max_workers=cfg.trial_workers, thread_name_prefix="trial"
            ) as pool:
                records = list(pool.map(one, indices))
        else:
            records = [one(i) for i in indices]
    finally:
        for r in runners:
            r.close()
    metrics = scenario_metrics(records)
    write_atomic(
        out_dir / "scenario.json",
        json.dumps(
            {
                "env": task.id,
                "model": model.id,
                "planner": spec.id,
                "horizon": spec.horizon,
                "warm_start": spec.warm_start,
                "budget": spec.budget,
                **metrics.as_dict(),
                **model.describe(),
            },
            indent=2,
        ),
    )
    return ScenarioResult(tuple(records), metrics, out_dir)


def format_metrics(m: ScenarioMetrics) -> str:
    def f(v):
        return "-" if v is None else f"{v:.3f}"

    return (
        f"GAR {f(m.GAR)}  TCR {f(m.TCR)}  CFP {f(m.CFP)}  PCR {f(m.PCR)}  NCR {f(m.NCR)}  "
        f"valid {m.n_valid}  invalid {m.n_invalid}"
    )
