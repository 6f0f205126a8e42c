"""MLflow records: one scenario run per Hydra job, one nested trial run per initial condition
(``interfaces.md``, "MLflow records"). mlflow is imported here only, on first use.

Writers in several processes share one store: every write retries on a locked SQLite database
(or a busy tracking server) with back-off, and a process's threads write through one lock.
Resume: a trial of the same scenario (``vlmplan.scenario``) already recorded as FINISHED, and
valid or broken by the motion stack, is skipped; one the service or a bug broke runs again.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import json
import logging
import os
import queue
import random
import socket
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from omegaconf import DictConfig, OmegaConf

import vlmplan
from vlmplan.metrics import ScenarioMetrics, TrialOutcome
from vlmplan.provenance import git_commit
from vlmplan.records import RETRIED_CAUSES, TrialMetrics, TrialRecord
from vlmplan.scenario import Scenario

log = logging.getLogger(__name__)
T = TypeVar("T")

KIND, TRIAL, VALID, REASON, CAUSE = (
    "vlmplan.kind",
    "vlmplan.trial",
    "vlmplan.valid",
    "vlmplan.invalid_reason",
    "vlmplan.invalid_cause",
)
SCENARIO, LABEL, MODEL_LABEL, PLANNER_LABEL = (
    "vlmplan.scenario",
    "vlmplan.label",
    "vlmplan.model_label",
    "vlmplan.planner_label",
)
FIRST_ANSWER, FIRST_FROM, PAIR, PID, HOST = (
    "vlmplan.first_answer",
    "vlmplan.first_plan_from",
    "vlmplan.pair",
    "vlmplan.pid",
    "vlmplan.host",
)
PARENT = "mlflow.parentRunId"
# The MLflow UI opens an experiment on its model-training view (the runs table) with this kind,
# not on the GenAI traces page; the note is the experiment's description.
STUDY_VIEW = "study"  # the UI's shared view of the study: ?viewStateShareKey=study
_STUDY_COLUMNS = ("GAR", "TCR", "CFP", "PCR", "NCR", "n_valid", "n_invalid", "cfp_n")
EXPERIMENT_TAGS = {
    "mlflow.experimentKind": "custom_model_development",
    # The runs table with the study's metrics as its columns (the UI's "shared view" format).
    f"mlflow.sharedViewState.{STUDY_VIEW}": json.dumps(
        {
            "selectedColumns": [f"metrics.`{m}`" for m in _STUDY_COLUMNS],
            "orderByKey": "attributes.start_time",
            "orderByAsc": False,
        }
    ),
    "mlflow.note.content": (
        "vlmplan: LLM/VLM high-level planners for pick-and-place. One run per scenario "
        "(task/model/planner) with GAR, TCR, CFP, PCR, NCR and the valid trials as metrics; "
        "its trials are nested under it (expand a row), each with trial.json and "
        "storyboard.png among its artifacts."
    ),
}


def ui_url(experiment_id: str, base: str = "http://127.0.0.1:5000") -> str:
    """The MLflow UI's runs table of the experiment, in the study's view."""
    return f"{base}/#/experiments/{experiment_id}/runs?viewStateShareKey={STUDY_VIEW}"


def tracking_uri(cfg: DictConfig) -> str:
    """``MLFLOW_TRACKING_URI`` if set, else ``tracking.uri``, else ``mlflow.db`` here."""
    return (
        os.environ.get("MLFLOW_TRACKING_URI")
        or cfg.tracking.uri
        or f"sqlite:///{Path.cwd() / 'mlflow.db'}"
    )


def invalid_cause_of(tags: dict[str, str]) -> str:
    """A trial run's invalid cause ("" when valid); read from the reason for runs recorded
    before the cause had a tag of its own."""
    if tags.get(VALID) == "true":
        return ""
    cause = tags.get(CAUSE)
    if cause:
        return cause
    reason = tags.get(REASON, "")
    if reason.startswith("motion stack failure"):
        return "motion"
    return "service" if reason.startswith("model service failed") else "internal"


def outcome_from_run(run: Any) -> TrialOutcome:
    """What the scenario rates need of a trial run (the inverse of :meth:`Tracker.log_trial`)."""
    m = run.data.metrics
    tags = run.data.tags
    return TrialOutcome(
        int(tags[TRIAL]),
        tags.get(VALID) == "true",
        TrialMetrics(
            goal_achieved=bool(m.get("goal_achieved", 0.0)),
            task_completed=bool(m.get("task_completed", 0.0)),
            final_plan_correct=bool(m.get("final_plan_correct", 0.0)),
            violations=(),
            positive_corrections=int(m.get("positive_corrections", 0)),
            possible_positive_corrections=int(m.get("possible_positive_corrections", 0)),
            negative_corrections=int(m.get("negative_corrections", 0)),
            possible_negative_corrections=int(m.get("possible_negative_corrections", 0)),
        ),
        invalid_cause_of(tags),
    )


def latest_by_trial(runs: list) -> dict[int, Any]:
    """Trial index -> the latest finished trial run of that initial condition."""
    out: dict[int, Any] = {}
    for run in sorted(runs, key=lambda r: (r.info.start_time, r.info.run_id)):
        out[int(run.data.tags[TRIAL])] = run
    return out


def _lock_path(uri: str, experiment: str, key: str) -> Path:
    if uri.startswith("sqlite:///"):
        uri = "sqlite:///" + str(Path(uri[len("sqlite:///") :]).resolve())
    digest = hashlib.sha256(f"{uri}|{experiment}|{key}".encode()).hexdigest()[:24]
    return Path(tempfile.gettempdir()) / "vlmplan-locks" / f"{digest}.lock"


@contextlib.contextmanager
def scenario_lock(uri: str, experiment: str, key: str, label: str) -> Iterator[None]:
    """One process at a time runs a scenario of a store (on this machine): a second sweep of it
    waits, saying which process holds it, then finds the trials done."""
    path = _lock_path(uri, experiment, key)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            log.warning("%s: %s is running this scenario; waiting for it to finish", label, holder)
            fcntl.flock(handle, fcntl.LOCK_EX)
        handle.seek(0)
        handle.truncate()
        handle.write(f"process {os.getpid()} on {socket.gethostname()}")
        handle.flush()
        try:
            yield
        finally:
            handle.seek(0)
            handle.truncate()
            handle.flush()
            fcntl.flock(handle, fcntl.LOCK_UN)


class TrackingError(RuntimeError):
    """The MLflow store cannot be used (it does not answer, or it went away): the job stops,
    naming the store; the trial records already written stay on disk."""


# MLflow's own HTTP retries, bounded (its defaults retry for minutes); the user's values win.
_HTTP_DEFAULTS = {
    "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "2",
    "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
    "MLFLOW_HTTP_REQUEST_TIMEOUT": "60",
}
_TRANSIENT_CODES = ("TEMPORARILY_UNAVAILABLE", "RESOURCE_EXHAUSTED", "REQUEST_LIMIT_EXCEEDED")


def _transient(err: BaseException) -> bool:
    """Known-transient failures only: a locked or busy SQLite store, a server that says it is
    unavailable or rate-limits, a dropped connection or a time-out of a server mid-sweep."""
    import sqlite3

    import requests
    import sqlalchemy.exc
    from mlflow.exceptions import MlflowException

    seen: BaseException | None = err
    for _ in range(8):  # the exception and what caused it
        if seen is None:
            return False
        text = str(seen).lower()
        if isinstance(seen, (sqlalchemy.exc.OperationalError, sqlite3.OperationalError)):
            return "locked" in text or "busy" in text
        if isinstance(seen, MlflowException) and (
            seen.error_code in _TRANSIENT_CODES or "database is locked" in text
        ):
            return True
        if isinstance(seen, (requests.exceptions.ConnectionError, requests.exceptions.Timeout)):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _retrying(what: str, fn: Callable[[], T], attempts: int = 12) -> T:
    """Retry an MLflow call on a known-transient failure, with jittered back-off (at most
    about 25 s of waiting in all); anything else, or the last failure, raises at once."""
    for attempt in range(attempts):
        try:
            return fn()
        except Exception as err:
            if not _transient(err) or attempt == attempts - 1:
                raise
            delay = min(5.0, 0.05 * 2**attempt) * (0.5 + random.random())
            log.debug("%s: %s; retrying in %.2f s", what, err, delay)
            time.sleep(delay)
    raise AssertionError("unreachable")


def check_store(uri: str, timeout_s: float = 5.0) -> None:
    """Before the first trial: a tracking server must answer within seconds, else
    :class:`TrackingError` naming it (a SQLite file is checked by opening it)."""
    for name, value in _HTTP_DEFAULTS.items():
        os.environ.setdefault(name, value)
    if not uri.startswith(("http://", "https://")):
        return
    import urllib.error
    import urllib.request

    try:
        urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout_s).close()
    except urllib.error.HTTPError:
        return  # it answered
    except (urllib.error.URLError, OSError) as err:
        reason = getattr(err, "reason", err)
        raise TrackingError(
            f"the MLflow tracking server at {uri} does not answer ({reason}); start it, or point "
            "tracking.uri (or MLFLOW_TRACKING_URI) at a store that exists"
        ) from None


@contextlib.contextmanager
def _store_init_lock(uri: str):
    """An exclusive file lock beside a SQLite store (a no-op for other stores)."""
    if not uri.startswith("sqlite:///"):
        yield
        return
    path = Path(uri[len("sqlite:///") :])
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(str(path) + ".lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def search_all_runs(client: Any, experiment_id: str, filter_string: str) -> list:
    """Every active run of the experiment that matches, page by page, retried on a busy store."""
    from mlflow.entities import ViewType

    runs: list = []
    token: str | None = None
    while True:
        page = _retrying(
            "search runs",
            functools.partial(
                client.search_runs,
                [experiment_id],
                filter_string,
                ViewType.ACTIVE_ONLY,
                1000,
                page_token=token,
            ),
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def open_experiment(uri: str, name: str) -> tuple[Any, str | None]:
    """A client of the store and the experiment's id (None if there is none), for readers."""
    from mlflow.tracking import MlflowClient

    with _store_init_lock(uri):  # never read a store that another process is creating
        client = MlflowClient(tracking_uri=uri)
        experiment = _retrying("get experiment", lambda: client.get_experiment_by_name(name))
    return client, experiment.experiment_id if experiment is not None else None


class _Writer:
    """The thread that records a job's trials in MLflow, in the order they finish.

    A trial thread hands its finished record over and goes on (its files are already on disk):
    with 16 trials finishing together, each waited for the others' records under one lock, and
    every store call of theirs competed with the trials' own work. A failure of the store is
    raised in the next trial that finishes and by :meth:`flush`; the trials after it are not
    recorded (their files stay on disk, and a rerun records them)."""

    def __init__(self, write: Callable[..., Any]) -> None:
        self._write = write
        self._queue: queue.Queue = queue.Queue()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._serve, name="mlflow-writer", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self.error is None:
                    self._write(*item)
            except BaseException as err:
                self.error = err
            finally:
                self._queue.task_done()

    def submit(self, *item: Any) -> None:
        if self.error is not None:
            raise self.error
        self._queue.put(item)

    def flush(self) -> None:
        """Wait until every trial handed over is recorded; raise the store's failure, if any."""
        self._queue.join()
        if self.error is not None:
            raise self.error

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join()


class Tracker:
    """The MLflow side of one job: its scenario run and its trial runs."""

    def __init__(
        self,
        cfg: DictConfig,
        scenario: Scenario,
        model_info: dict[str, str],
        planner: dict[str, Any],
    ) -> None:
        from mlflow.tracking import MlflowClient

        self.uri = tracking_uri(cfg)
        check_store(self.uri)
        self.cfg = cfg
        self.scenario = scenario
        self.experiment = cfg.tracking.experiment
        self._lock = threading.Lock()
        name = self.experiment
        # The first use of a SQLite store creates its schema; two processes doing that at once
        # collide (MLflow's migrations are not concurrent-safe), so they take turns.
        with _store_init_lock(self.uri):
            self.client = MlflowClient(tracking_uri=self.uri)
            experiment = _retrying(
                "get experiment", lambda: self.client.get_experiment_by_name(name)
            )
            if experiment is None:
                self.experiment_id = _retrying(
                    "create experiment",
                    lambda: self.client.create_experiment(name, tags=EXPERIMENT_TAGS),
                )
            else:
                self.experiment_id = experiment.experiment_id
                missing = {k: v for k, v in EXPERIMENT_TAGS.items() if k not in experiment.tags}
                for key, value in missing.items():  # a store made before these tags existed
                    _retrying(
                        "tag experiment",
                        functools.partial(
                            self.client.set_experiment_tag, self.experiment_id, key, value
                        ),
                    )
        self.params = {
            "env": cfg.env.id,
            "model": cfg.model.id,
            "planner": cfg.planner.id,
            "horizon": str(planner["horizon"]),
            "warm_start": str(planner["warm_start"]),
            "budget": str(planner["budget"]),
            "trials": str(cfg.trials),
            "release_checks": str(cfg.motion.release_checks).lower(),
            "vlmplan_version": vlmplan.__version__,
            "git_commit": git_commit(),
            "model_string": model_info.get("model_string", ""),
            "endpoint": model_info.get("endpoint", ""),
        }
        self.tags = {
            SCENARIO: scenario.key,
            LABEL: scenario.label,
            MODEL_LABEL: scenario.model_label,
            PLANNER_LABEL: scenario.planner_label,
            PAIR: scenario.pair_key,
            PID: str(os.getpid()),
            HOST: socket.gethostname(),
        }
        self.run_name = scenario.label
        self.scenario_run_id: str | None = None
        self._writer: _Writer | None = None

    def lock(self) -> contextlib.AbstractContextManager[None]:
        """Held while this job runs the scenario (see :func:`scenario_lock`)."""
        return scenario_lock(self.uri, self.experiment, self.scenario.key, self.scenario.label)

    # -- resume --------------------------------------------------------------------------------
    def _search(self, filter_string: str) -> list:
        return search_all_runs(self.client, self.experiment_id, filter_string)

    def recorded_trials(self) -> dict[int, Any]:
        """Trial index -> the latest finished trial run of this scenario."""
        return latest_by_trial(
            self._search(
                f"tags.`{KIND}` = 'trial' and tags.`{SCENARIO}` = '{self.scenario.key}' "
                "and attributes.status = 'FINISHED'"
            )
        )

    def done_trials(self) -> set[int]:
        """The trials a plain rerun skips: valid ones, and those the motion stack broke (a
        rerun would break them again); the service's and internal failures run again."""
        return {
            index
            for index, run in self.recorded_trials().items()
            if invalid_cause_of(run.data.tags) not in RETRIED_CAUSES
        }

    def mark_orphans_killed(self) -> int:
        """Runs of this scenario left RUNNING by a process that is gone are marked KILLED (not
        counted). Called with the scenario lock held, so no live process of this machine is
        writing them; a run of a process still alive here is left alone."""
        runs = self._search(
            f"tags.`{SCENARIO}` = '{self.scenario.key}' and attributes.status = 'RUNNING'"
        )
        killed = 0
        for run in runs:
            if _process_alive(run.data.tags):
                continue
            _retrying(
                "mark killed",
                functools.partial(self.client.set_terminated, run.info.run_id, "KILLED"),
            )
            killed += 1
        return killed

    # -- writing -------------------------------------------------------------------------------
    def resume_or_start_scenario(self, rerun: bool) -> str:
        """Reopen this scenario's latest run (a resumed sweep), or start one."""
        if not rerun:
            runs = self._search(
                f"tags.`{KIND}` = 'scenario' and tags.`{SCENARIO}` = '{self.scenario.key}'"
            )
            if runs:
                run = max(runs, key=lambda r: r.info.start_time)
                _retrying(
                    "reopen scenario run",
                    lambda: self.client.update_run(run.info.run_id, status="RUNNING"),
                )
                tags = {PID: self.tags[PID], HOST: self.tags[HOST]}
                _retrying(
                    "tag scenario run",
                    lambda: self.client.log_batch(
                        run.info.run_id, tags=[_tag(k, v) for k, v in tags.items()]
                    ),
                )
                self.scenario_run_id = run.info.run_id
                return run.info.run_id
        return self.start_scenario()

    def scenario_outcomes(self) -> list[TrialOutcome]:
        """Every recorded trial of this scenario, the latest per initial condition."""
        self.flush()
        return [outcome_from_run(run) for _, run in sorted(self.recorded_trials().items())]

    def start_scenario(self) -> str:
        from mlflow.entities import Param

        tags = {KIND: "scenario", **self.tags, "mlflow.runName": self.run_name}
        run = _retrying(
            "create scenario run",
            lambda: self.client.create_run(self.experiment_id, tags=tags, run_name=self.run_name),
        )
        run_id = run.info.run_id
        _retrying(
            "log scenario params",
            lambda: self.client.log_batch(
                run_id, params=[Param(k, v) for k, v in self.params.items()]
            ),
        )
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "config.yaml"
            path.write_text(OmegaConf.to_yaml(self.cfg, resolve=True), encoding="utf-8")
            _retrying("log config", lambda: self.client.log_artifact(run_id, str(path)))
        self.scenario_run_id = run_id
        return run_id

    def log_trial(self, record: TrialRecord, files: Path) -> None:
        """Record a finished trial as a nested trial run: tags, params, metrics and the files
        in ``files`` (its ``trial.json`` and images) as its artifacts. The writing happens on
        the job's writer thread; :meth:`flush` waits for it."""
        if self._writer is None:
            self._writer = _Writer(self._write_trial)
        self._writer.submit(record, files)

    def flush(self) -> None:
        """Every trial handed to :meth:`log_trial` is in the store (or its failure raised)."""
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        """End the writer thread (after the trials handed over are written)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def _write_trial(self, record: TrialRecord, files: Path) -> str:
        """One nested trial run, in four store calls: the run with its tags, its metrics and
        params in one batch, its files, its end."""
        from mlflow.entities import Metric, Param

        assert self.scenario_run_id is not None
        now = int(time.time() * 1000)
        first = record.queries[0].response if record.queries else None
        tags = {
            KIND: "trial",
            TRIAL: str(record.trial),
            VALID: str(record.valid).lower(),
            REASON: record.invalid_reason,
            CAUSE: record.invalid_cause,
            **self.tags,
            FIRST_FROM: record.first_plan_from[:250],
            FIRST_ANSWER: hashlib.sha256(first.encode()).hexdigest()[:16] if first else "",
            PARENT: self.scenario_run_id,
            "mlflow.runName": f"{self.run_name}/{record.trial:02d}",
        }
        m = record.metrics
        values = {
            "goal_achieved": float(m.goal_achieved),
            "task_completed": float(m.task_completed),
            "final_plan_correct": float(m.final_plan_correct),
            "positive_corrections": m.positive_corrections,
            "possible_positive_corrections": m.possible_positive_corrections,
            "negative_corrections": m.negative_corrections,
            "possible_negative_corrections": m.possible_negative_corrections,
            "queries": len(record.queries),
            "generation_failures": record.generation_failures,
            "actions_executed": record.actions_executed,
            "actions_failed": record.actions_failed,
            "prompt_tokens": record.prompt_tokens,
            "completion_tokens": record.completion_tokens,
            "cost_usd": record.cost_usd,
            "cache_hits": record.cache_hits,
            "wall_s": record.wall_s,
            "model_s": record.model_s,
            "motion_s": record.motion_s,
            "render_s": record.render_s,
            "robot_s": record.robot_s,
        }
        metrics = [Metric(k, float(v), now, 0) for k, v in values.items()]
        metrics += [
            Metric("violations", float(v), now, step) for step, v in enumerate(m.violations)
        ]
        with self._lock:
            run = _retrying(
                "create trial run",
                lambda: self.client.create_run(
                    self.experiment_id, tags=tags, run_name=tags["mlflow.runName"]
                ),
            )
            run_id = run.info.run_id
            try:
                _retrying(
                    "log trial",
                    lambda: self.client.log_batch(
                        run_id,
                        metrics=metrics,
                        params=[Param(k, v) for k, v in self.params.items()],
                    ),
                )
                _retrying(
                    "log trial artifacts", lambda: self.client.log_artifacts(run_id, str(files))
                )
                _retrying(
                    "finish trial run", lambda: self.client.set_terminated(run_id, "FINISHED")
                )
            except BaseException:
                _retrying("fail trial run", lambda: self.client.set_terminated(run_id, "FAILED"))
                raise
        return run_id

    def finish_scenario(self, metrics: ScenarioMetrics) -> None:
        from mlflow.entities import Metric

        self.flush()
        run_id = self.scenario_run_id
        assert run_id is not None
        now = int(time.time() * 1000)
        values = {k: v for k, v in metrics.as_dict().items() if v is not None}
        with self._lock:
            _retrying(
                "log scenario metrics",
                lambda: self.client.log_batch(
                    run_id,
                    metrics=[Metric(k, float(v), now, 0) for k, v in values.items()],
                ),
            )
            _retrying(
                "finish scenario run",
                lambda: self.client.set_terminated(run_id, "FINISHED"),
            )

    def fail_scenario(self) -> None:
        """The job failed or was stopped: the trials that finished are recorded (unless the
        store is what failed), then the scenario run is marked FAILED."""
        try:
            self.flush()
        except Exception as err:
            log.debug("trials not recorded: %s", err)
        run_id = self.scenario_run_id
        if run_id is not None:
            _retrying("fail scenario run", lambda: self.client.set_terminated(run_id, "FAILED"))


def _tag(key: str, value: str) -> Any:
    from mlflow.entities import RunTag

    return RunTag(key, value)


def _process_alive(tags: dict[str, str]) -> bool:
    """Whether the process that wrote a run is still running on this machine."""
    if tags.get(HOST) != socket.gethostname() or not tags.get(PID, "").isdigit():
        return False
    pid = int(tags[PID])
    if pid == os.getpid():
        return False  # this process holds the lock: a run of its own left RUNNING is dead
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
