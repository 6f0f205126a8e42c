"""Run one scenario (task x model) with one planner: every trial, its records, the metrics."""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from omegaconf import DictConfig

import vlmplan.config  # noqa: F401  (installs the model facts scenario_of needs)
from vlmplan.budget import gated, spend_gate
from vlmplan.config import auto_in_flight, resolved_trial_workers
from vlmplan.jobdir import Claim
from vlmplan.metrics import ScenarioMetrics, TrialOutcome, scenario_metrics
from vlmplan.models import build_model
from vlmplan.models.base import PlannerModel
from vlmplan.planner_spec import PlannerSpec
from vlmplan.planners import Planner, build_planner
from vlmplan.planning.loop import TrialRunner
from vlmplan.planning.pairing import FirstAnswers
from vlmplan.planning.settings import TrialSettings
from vlmplan.planning.view_cache import ViewCache
from vlmplan.records import TrialRecord, write_atomic
from vlmplan.scenario import Scenario, scenario_of
from vlmplan.tasks import get_task
from vlmplan.tasks.spec import TaskSpec
from vlmplan.trial_page import trial_page
from vlmplan.uris import redact

if TYPE_CHECKING:
    from vlmplan.recorder import RemoteTracker
    from vlmplan.tracking import Tracker

log = logging.getLogger(__name__)
# Called with each trial record and its images as the trial ends (the progress display).
OnTrial = Callable[[TrialRecord, dict[str, bytes]], None]
ALWAYS_STORED = ("motion.gif", "storyboard.png", "trial.html")  # each has its own switch


@dataclass(frozen=True)
class ScenarioResult:
    records: tuple[TrialRecord, ...]  # the trials this job ran (not those resumed past)
    metrics: ScenarioMetrics  # over every recorded trial of the scenario
    out_dir: Path
    tracking_uri: str | None = None
    scenario_run_id: str | None = None


def prepare_model(cfg: DictConfig) -> PlannerModel:
    """Build the model and check it can run: before any trial (a missing key fails here).
    Keys come from the environment, or from the ``.env`` file named by ``env_file``."""
    if cfg.get("env_file"):
        from vlmplan.credentials import load_env_file

        names, ignored = load_env_file(cfg.env_file)
        log.info("env_file: set %s", ", ".join(names) or "nothing new")
        if ignored:
            log.warning(
                "env_file: ignored %s (only keys are read from it: names with API_KEY, _KEY, "
                "TOKEN, SECRET, PASSWORD or CREDENTIAL, and none that changes how the process runs)",
                ", ".join(ignored),
            )
    model = build_model(cfg.model, cfg.cache.dir if cfg.cache.enabled else None)
    model.check_ready()
    return model


def run_scenario(
    cfg: DictConfig,
    out_dir: Path,
    model: PlannerModel | None = None,
    on_trial: OnTrial | None = None,
) -> ScenarioResult:
    """Run the job's trials (those not yet recorded, unless ``rerun``), record each, and
    return the scenario's metrics over all of its recorded trials. The records go to
    ``out_dir``, or to a folder inside it while another job writes there or it holds the
    records of another scenario or store (:func:`vlmplan.jobdir.job_folder`; the result's
    ``out_dir`` says which)."""
    from vlmplan.jobdir import job_folder

    with job_folder(out_dir, folder_claim(cfg)) as own_dir:
        return _run_scenario(cfg, own_dir, model, on_trial)


def folder_claim(cfg: DictConfig) -> Claim:
    """Whose records a job of ``cfg`` writes: its scenario's, in its store and experiment."""
    return Claim(scenario_of(cfg).key, claimed_store(cfg))


def claimed_store(cfg: DictConfig) -> str:
    """The store part of a folder's claim: the store's one spelling (no password) and the
    experiment; ``untracked`` without tracking."""
    from vlmplan.uris import identity, resolve_uri

    if not cfg.tracking.enabled:
        return "untracked"
    return f"{identity(resolve_uri(cfg.tracking.uri))} {cfg.tracking.experiment}"


@dataclass(frozen=True)
class Job:
    """One job's parts, built once from its config: the task, model, planner (and its spec
    for the task), the scenario, the trials' settings, and where its records go."""

    cfg: DictConfig
    out_dir: Path
    task: TaskSpec
    model: PlannerModel
    planner: Planner
    spec: PlannerSpec
    scenario: Scenario
    settings: TrialSettings
    on_trial: OnTrial | None

    @classmethod
    def of(
        cls, cfg: DictConfig, out_dir: Path, model: PlannerModel, on_trial: OnTrial | None
    ) -> Job:
        task = get_task(cfg.env.id)
        planner = build_planner(cfg.planner)
        settings = TrialSettings.from_config(cfg, model.takes_images)
        spec = planner.resolve(task.k)
        return cls(cfg, out_dir, task, model, planner, spec, scenario_of(cfg), settings, on_trial)

    def description(self) -> dict[str, Any]:
        """What the job measures (:func:`description_of`)."""
        return description_of(self.cfg, self.scenario, self.spec)


def description_of(
    cfg: DictConfig, scenario: Scenario | None = None, spec: PlannerSpec | None = None
) -> dict[str, Any]:
    """What a job of ``cfg`` measures, as its scenario run's params and ``scenario.json`` say
    it (with the model's own ``describe()`` beside it): the one description of a scenario."""
    scenario = scenario or scenario_of(cfg)
    spec = spec or build_planner(cfg.planner).resolve(get_task(cfg.env.id).k)
    return {
        "env": str(cfg.env.id),
        "model": str(cfg.model.id),
        "planner": spec.id,
        "label": scenario.label,
        "scenario": scenario.key,
        "horizon": spec.horizon,
        "warm_start": spec.warm_start,
        "budget": spec.budget,
        "release_checks": bool(cfg.motion.release_checks),
    }


def _run_scenario(
    cfg: DictConfig, out_dir: Path, model: PlannerModel | None, on_trial: OnTrial | None
) -> ScenarioResult:
    job = Job.of(cfg, out_dir, model or prepare_model(cfg), on_trial)
    if not cfg.tracking.enabled:
        warm_up(job.model)
        return _run_trials(job, None)
    from vlmplan import recorder
    from vlmplan.store import TrackingError, error_name, from_store, resolve_uri

    uri = resolve_uri(cfg.tracking.uri)
    described = {**job.description(), **job.model.describe()}
    try:
        tracker: Tracker | recorder.RemoteTracker
        if recorder.wanted(cfg, recorder.started()):  # its own process (vlmplan/recorder.py)
            tracker = recorder.RemoteTracker(cfg, job.scenario, described)
            warm_up(job.model)  # while the recorder opens the store
        else:
            from vlmplan.tracking import Tracker

            warm_up(job.model)
            tracker = Tracker(cfg, job.scenario, described)
        with tracker.lock():
            return _run_trials(job, tracker)
    except TrackingError:
        raise
    except Exception as err:
        if from_store(err):
            raise TrackingError(
                f"the MLflow store at {redact(uri)} failed or did not answer within "
                f"tracking.wait_s={cfg.tracking.wait_s:g} s: {error_name(err)}: "
                f"{redact(str(err))[:300]}; the trials run so far are in {out_dir / 'trials'}"
            ) from err
        raise


class _WarmUp(threading.Thread):
    """A model's ``warm_up`` on a thread of its own (:func:`warm_up_behind`); its error, if
    it raised one, is raised again by :func:`warm_up`."""

    def __init__(self, warm: Callable[[], None]) -> None:
        super().__init__(name="warm-up", daemon=True)
        self.warm = warm
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self.warm()
        except BaseException as err:  # the job's thread raises it (warm_up)
            self.error = err


_warming: dict[int, _WarmUp] = {}  # by id(model): warm-ups under way on a thread


def warm_up_behind(model: PlannerModel) -> None:
    """Start the model's ``warm_up`` on a thread of its own, for the job's set-up to go on
    meanwhile (the command's, where mlflow is not imported in this process: two imports at
    once on two threads hand the interpreter lock back and forth, and each takes longer);
    :func:`warm_up` waits for it."""
    warm = getattr(model, "warm_up", None)
    if callable(warm) and id(model) not in _warming:
        _warming[id(model)] = thread = _WarmUp(warm)
        thread.start()


def warm_up(model: PlannerModel) -> None:
    """The model's ``warm_up`` (litellm's import, for one), where it has one (a model of the
    :class:`~vlmplan.models.base.PlannerModel` protocol alone need not), or the end of the
    one :func:`warm_up_behind` started."""
    thread = _warming.pop(id(model), None)
    if thread is not None:
        thread.join()
        if thread.error is not None:
            raise thread.error
        return
    warm = getattr(model, "warm_up", None)
    if callable(warm):
        warm()


def _run_trials(job: Job, tracker: Tracker | RemoteTracker | None) -> ScenarioResult:
    """Run the trials not yet recorded, then the scenario's metrics over all of its trials."""
    todo = _todo(job, tracker)
    trials = Trials(job, tracker, len(todo))
    try:
        records = trials.run_all(todo)
        if tracker is not None:
            tracker.flush()  # every finished trial in the store, or the store's failure
    except BaseException:
        if tracker is not None:
            tracker.fail_scenario()
        raise
    finally:
        trials.close()
        if tracker is not None:
            tracker.close()
        _give_back_memory()
    outcomes: list[TrialOutcome] | list[TrialRecord] = records
    if tracker is not None:
        outcomes = tracker.scenario_outcomes()  # every trial under the key, whatever `trials`
    metrics = scenario_metrics(outcomes)
    run_id = None
    if tracker is not None:
        tracker.finish_scenario(metrics)
        run_id = tracker.scenario_run_id
    scenario_json = {
        **job.description(),
        **metrics.as_dict(),
        **job.model.describe(),
        "trial_workers": resolved_trial_workers(job.cfg),  # how it ran: auto resolved
        "requests_in_flight_max": auto_in_flight(job.cfg),  # auto's share; null: no bound
        "mlflow_run_id": run_id,
        "store": claimed_store(job.cfg),  # the folder's claim (vlmplan.jobdir) names it too
    }
    write_atomic(job.out_dir / "scenario.json", json.dumps(scenario_json, indent=2))
    uri = tracker.uri if tracker else None
    return ScenarioResult(tuple(records), metrics, job.out_dir, uri, run_id)


def _todo(job: Job, tracker: Tracker | RemoteTracker | None) -> list[int]:
    """The initial conditions to run: all of ``trials``, less those recorded (unless
    ``rerun``); with a tracker, orphaned runs are marked and the scenario run is opened."""
    cfg, name = job.cfg, job.scenario.label
    todo = list(range(cfg.trials))
    if tracker is None:
        return todo
    from vlmplan.recorder import RemoteTracker

    free = bool(getattr(job.model, "queries_free", False))  # a model's query paid for: wait
    if free and isinstance(tracker, RemoteTracker) and tracker.begin_unasked(cfg.rerun):
        return todo  # nothing recorded under the key: the trials need not wait for the store
    killed = tracker.mark_orphans_killed()
    if killed:
        log.warning(
            "%s: marked %d run(s) left RUNNING by a process that is gone as KILLED", name, killed
        )
    _check_code_versions(tracker, name, cfg.resume.strict)
    if not cfg.rerun:
        done = tracker.done_trials()
        todo = [i for i in todo if i not in done]
        if len(todo) < cfg.trials:
            log.info(
                "%s: %d of %d trials already recorded; running %d",
                name,
                cfg.trials - len(todo),
                cfg.trials,
                len(todo),
            )
    # Also with nothing left to run: the scenario run is finished with its metrics.
    tracker.resume_or_start_scenario(cfg.rerun)
    return todo


def _give_back_memory() -> None:
    """Return the heap a job freed to the system (glibc's ``malloc_trim``; nothing elsewhere):
    a job's views, PNGs and blobs come and go in pieces of hundreds of KB, and the next job of
    a sweep's process would otherwise find its memory scattered among them."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        ctypes.CDLL(name).malloc_trim(0)
    except (OSError, AttributeError, TypeError):
        return


def _view_cache(job: Job) -> ViewCache | None:
    """The views drawn before, by state (``cache.views_mb``; none with the cache off or for a
    model that takes no images)."""
    cache = job.cfg.cache
    if not (cache.enabled and cache.views_mb > 0 and job.model.takes_images):
        return None
    return ViewCache(cache.dir, cache.views_mb)


class Trials:
    """A job's trials on ``trial_workers`` threads: one runner per thread, each trial's files
    written and recorded as it ends, and no new trial once one has failed the job."""

    def __init__(self, job: Job, tracker: Tracker | RemoteTracker | None, todo: int) -> None:
        self.job, self.tracker = job, tracker
        self.first_answers = FirstAnswers(job.cfg.cache.dir)
        self.view_cache = _view_cache(job)
        self.local = threading.local()
        self.runners: list[TrialRunner] = []
        self.lock = threading.Lock()
        self.stop = threading.Event()  # set when the job must end: no new trial starts
        self.progress = _progress(job.scenario.label, job.cfg.trials, todo)
        # a model that reviews each record (a replay: where the outcome differs from its source)
        self.reviewer = job.model if isinstance(job.model, Reviewer) else None
        self.spend = spend_gate(job.cfg, tracker, job.scenario.label)  # budget.usd, or None

    def runner(self) -> TrialRunner:
        """This thread's runner (its own scene and executor)."""
        if not hasattr(self.local, "runner"):
            job = self.job
            self.local.runner = TrialRunner(
                job.task,
                job.model,
                job.planner,
                job.settings,
                job.scenario,
                self.first_answers,
                self.view_cache,
            )
            with self.lock:
                self.runners.append(self.local.runner)
        return self.local.runner

    def run_all(self, todo: list[int]) -> list[TrialRecord]:
        """Run the trials, in order or on the job's threads; Ctrl-C or a fatal error stops
        the queued ones from starting."""
        from tqdm.contrib.logging import logging_redirect_tqdm

        from vlmplan.models.requests import in_flight_at_most

        workers = resolved_trial_workers(self.job.cfg)
        in_flight = auto_in_flight(self.job.cfg)
        if todo:
            bound = "" if in_flight is None else f", at most {in_flight} request(s) in flight"
            log.info("%s: %d trial(s), %d at once (trial_workers=%s)%s", self.job.scenario.label,
                     len(todo), min(workers, len(todo)), self.job.cfg.trial_workers, bound)  # fmt: skip
        with logging_redirect_tqdm(), in_flight_at_most(in_flight):  # log lines above the bar
            if workers == 1:
                done = [self.one(i) for i in todo]
            else:
                with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="trial") as pool:
                    futures = [pool.submit(self.one, i) for i in todo]
                    try:
                        done = [f.result() for f in futures]
                    except BaseException:
                        self.stop.set()
                        for f in futures:
                            f.cancel()
                        raise
        return [r for r in done if r is not None]

    def one(self, index: int) -> TrialRecord | None:
        """One trial: run, review, write its files, record it, report it."""
        if self.stop.is_set():
            return None
        try:  # budget.usd: no trial starts past the cap (BudgetReached, exit 5)
            with gated(self.spend, index) as spent:
                record, images = self.runner().run(index)
                spent(record.cost_usd)
        except BaseException:
            self.stop.set()
            raise
        name, cfg = self.job.scenario.label, self.job.cfg
        if self.reviewer is not None:
            differences = self.reviewer.review(record)
            for line in differences:
                log.warning("%s: %s", name, line)
            record = dataclasses.replace(record, notes=(*record.notes, *differences))
        made = dict(images)
        if cfg.record.trial_page:  # after the review: its notes are on the page
            pixels = self.runner().last_pixels
            made["trial.html"] = trial_page(record, images, pixels).encode("utf-8")
        stored = {n: data for n, data in made.items() if cfg.record.images or n in ALWAYS_STORED}
        files = _write_trial_files(self.job.out_dir / "trials" / f"{index:02d}", record, stored)
        if self.tracker is not None:
            self.tracker.log_trial(record, files)  # these files, none other of the folder
        if self.job.on_trial is not None:
            self.job.on_trial(record, images)
        with self.lock:
            self.progress.add(record)
        return record

    def close(self) -> None:
        self.progress.close()
        for r in self.runners:
            r.close()
        self.first_answers.close()
        if self.view_cache is not None:
            cache = self.view_cache
            log.info(
                "%s: views drawn %d, from views.sqlite %d",
                self.job.scenario.label,
                cache.misses,
                cache.hits,
            )
            cache.close()


@runtime_checkable
class Reviewer(Protocol):
    """A model that compares each trial's record with what it expected (the replay)."""

    def review(self, record: TrialRecord) -> list[str]: ...


def _write_trial_files(
    trial_dir: Path, record: TrialRecord, files: dict[str, bytes]
) -> tuple[Path, ...]:
    """Write a trial's ``trial.json``, images and page into its folder and return their paths:
    the files the trial run uploads. The folder is this scenario's
    (:func:`vlmplan.jobdir.job_folder`): a file an earlier job of it wrote under another name
    stays and is not uploaded; one under the same name, the same trial's older record, is
    replaced."""
    paths = [trial_dir / "trial.json"]
    record.write(paths[0])
    for file_name, data in files.items():
        paths.append(trial_dir / file_name)
        write_atomic(paths[-1], data)
    earlier = sorted(
        p.name
        for p in trial_dir.iterdir()
        if p.is_file() and not p.name.startswith(".") and p not in paths
    )
    if earlier:
        log.info("%s: left as they were (an earlier job's, not uploaded): %s", trial_dir,
                 ", ".join(earlier))  # fmt: skip
    return tuple(paths)


class ResumeError(ValueError):
    """A resume that ``resume.strict`` refuses: the job stops (exit 2) before any trial."""


def _check_code_versions(tracker: Tracker | RemoteTracker, name: str, strict: bool) -> None:
    """A scenario recorded by another code version is the same scenario (the key has no code
    version), but the mix is named: a warning, and with ``resume.strict`` a refusal."""
    others = tracker.other_code_versions()
    if not others:
        return
    mine = tracker.code_version
    if strict:
        raise ResumeError(
            f"{name}: its trials were recorded by code version(s) {', '.join(others)}, not this "
            f"one ({mine}); resume.strict=true refuses to mix them: use another "
            "tracking.experiment, or resume.strict=false (the summary's code_versions column "
            "then names every version behind the row)"
        )
    log.warning(
        "%s: resuming a scenario recorded by code version(s) %s with %s; the summary's "
        "code_versions column names them (resume.strict=true refuses such a mix)",
        name,
        ", ".join(others),
        mine,
    )


class _progress:
    """A progress bar per job on stderr: trials done of total, running TCR, ETA."""

    def __init__(self, name: str, total: int, todo: int) -> None:
        from tqdm import tqdm

        self.done = self.completed = self.valid = 0
        self.bar = tqdm(
            total=total,
            initial=total - todo,
            desc=name,
            unit="trial",
            file=sys.stderr,
            dynamic_ncols=True,
            mininterval=1.0,
            disable=None,
            leave=True,
        )

    def add(self, record: TrialRecord) -> None:
        self.done += 1
        self.valid += record.valid
        self.completed += record.valid and record.metrics.task_completed
        self.bar.set_postfix_str(
            f"TCR {self.completed / self.valid:.2f}" if self.valid else "TCR -", refresh=False
        )
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def format_metrics(m: ScenarioMetrics) -> str:
    """The job's printed line: every registered metric (``vlmplan.metrics.metrics_line``)."""
    from vlmplan.metrics import metrics_line

    return metrics_line(m)
