"""MLflow records of a job: one scenario run per Hydra job, one nested trial run per initial
condition (docs/sweeps.md, "MLflow records"); the store itself is ``vlmplan.store``.

Writers in several processes share one store: every write retries on a locked SQLite database
(or a busy tracking server) with back-off; a job's trials are written by one thread.
Resume: a trial of the same scenario (``vlmplan.scenario``) already recorded as FINISHED, and
valid or broken by the motion stack, is skipped; one the service or a bug broke runs again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import os
import shutil
import socket
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

import vlmplan
from vlmplan.concurrency import Writer
from vlmplan.metrics import ScenarioMetrics, TrialOutcome
from vlmplan.metrics import metrics as registered_metrics
from vlmplan.provenance import code_version_label, git_commit
from vlmplan.records import RETRIED_CAUSES, TrialRecord
from vlmplan.retry import retrying, store_gave_up
from vlmplan.scenario import Scenario
from vlmplan.store import (
    ATTEMPT,
    CODE_VERSION,
    HOST,
    KIND,
    LABEL,
    MODEL_LABEL,
    PAIR,
    PARENT,
    PID,
    PLANNER_LABEL,
    SCENARIO,
    TrackingError,
    check_store,
    from_mlflow,
    invalid_cause_of,
    latest_by_trial,
    open_client,
    resolve_uri,
    run_order,
    scenario_lock,
    search_all_runs,
    store_init_lock,
    to_mlflow,
)
from vlmplan.study_view import STUDY_VIEW
from vlmplan.study_view import ui_url as ui_url  # the view's address: vlmplan.study_view
from vlmplan.uris import redact, register_uri_secrets, sqlite_path

log = logging.getLogger(__name__)
__all__ = ["Tracker", "TrackingError", "experiment_tags", "ui_url"]

# The MLflow UI opens an experiment on its model-training view (the runs table) with this kind,
# not on the GenAI traces page; the note is the experiment's description.
VIEW_TAG = f"mlflow.sharedViewState.{STUDY_VIEW}"


# What a row is, in columns of their own and first (the run name column is cut at about 25
# characters): the task (a param), the model and planner labels (tags, the readable ones), each
# wide enough for its header and labels, so a row reads without widening anything.
ROW_COLUMNS = ("params.`env`", f"tags.`{MODEL_LABEL}`", f"tags.`{PLANNER_LABEL}`")
ROW_WIDTHS = {ROW_COLUMNS[0]: 110, ROW_COLUMNS[1]: 190, ROW_COLUMNS[2]: 160}  # pixels


def view_columns() -> tuple[str, ...]:
    """The study view's metrics: the study's metrics, the valid and invalid trials and CFP's
    denominator, then every other registered metric (``vlmplan.metrics``), in order."""
    study = (m.name for m in registered_metrics(study=True))
    others = (m.name for m in registered_metrics(study=False))
    return (*study, "n_valid", "n_invalid", "cfp_n", *others)


def _columns() -> list[str]:
    """The view's columns as the UI names them: what a row is, then the metrics."""
    return [*ROW_COLUMNS, *(f"metrics.`{m}`" for m in view_columns())]


def _view(columns: list[str]) -> str:
    return json.dumps(
        {
            "selectedColumns": columns,
            "columnOrder": columns,  # the UI's own order would put params and tags last
            "columnWidths": ROW_WIDTHS,
            "orderByKey": "attributes.start_time",
            "orderByAsc": False,
        }
    )


def experiment_tags() -> dict[str, str]:
    """The experiment's tags: the model-training view, the runs table with what a row is and
    the metrics as its columns (the UI's "shared view" format), and the note."""
    return {
        "mlflow.experimentKind": "custom_model_development",
        VIEW_TAG: _view(_columns()),
        "mlflow.note.content": (
            "vlmplan: LLM/VLM high-level planners for pick-and-place. One run per scenario "
            "(task/model/planner, also in columns of their own) with GAR, TCR, CFP, PCR, NCR "
            "and the valid trials as metrics; its trials are nested under it (expand a row), "
            "each with trial.json, trial.html and storyboard.png among its artifacts."
        ),
    }


def grown_view(stored: str | None) -> str | None:
    """A stored study view brought up to this code's: the columns it lacks (what a row is, a
    metric registered since) added after its own, which stay (a job without a plug-in never
    takes its column away, nor a column a user added); what a row is moved first in the
    column order; the row columns' widths where it has none. None when nothing changes, or
    the view is not one this code can read."""
    try:
        view = json.loads(stored) if stored else None
        columns = list(view["selectedColumns"]) if isinstance(view, dict) else None
        order = list(view.get("columnOrder") or columns or ()) if isinstance(view, dict) else None
        widths = dict(view.get("columnWidths") or {}) if isinstance(view, dict) else None
    except (ValueError, KeyError, TypeError, AttributeError):
        return None
    if not isinstance(view, dict) or columns is None or order is None or widths is None:
        return None
    wanted = _columns()
    columns += [c for c in wanted if c not in columns]
    rest = [c for c in order if c not in ROW_COLUMNS]
    order = [*ROW_COLUMNS, *rest, *(c for c in columns if c not in ROW_COLUMNS and c not in rest)]
    widths = {**ROW_WIDTHS, **widths}
    grown = {**view, "selectedColumns": columns, "columnOrder": order, "columnWidths": widths}
    return json.dumps(grown) if grown != view else None


def metric_shown(value: float | int) -> float:
    """A scenario run's metric as it is logged: four significant digits (the UI shows a value
    as logged, ``0.6666666666666666``), a count exactly. Only the UI reads these: the summary
    recomputes every metric from the trial runs."""
    return float(value) if isinstance(value, int) else float(f"{value:.4g}")


def __getattr__(name: str) -> Any:
    """``EXPERIMENT_TAGS``, as it was before the tags followed the metric registry: the tags
    of :func:`experiment_tags` as they are now."""
    if name == "EXPERIMENT_TAGS":
        return experiment_tags()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class Tracker:
    """The MLflow side of one job: its scenario run and its trial runs."""

    def __init__(
        self,
        cfg: DictConfig,
        scenario: Scenario,
        described: dict[str, Any],
        pid: int | None = None,
    ) -> None:
        """``described``: the job's description (``run.Job.description``, with the model's
        ``describe()``), of which the scenario run's params are made. ``pid``: the job's
        process, whose runs these are (this one's; the job's where a recorder process writes
        for it, ``vlmplan.recorder``)."""
        self.pid = os.getpid() if pid is None else int(pid)
        self.uri = resolve_uri(cfg.tracking.uri)
        register_uri_secrets(self.uri)
        check_store(self.uri, wait_s=cfg.tracking.wait_s)
        self.cfg = cfg
        self.scenario = scenario
        self.experiment = cfg.tracking.experiment
        self.client, self.experiment_id = self._open_experiment(self.experiment)
        self.params = {
            "env": str(described["env"]),
            "model": str(described["model"]),
            "planner": str(described["planner"]),
            "horizon": str(described["horizon"]),
            "warm_start": str(described["warm_start"]),
            "budget": str(described["budget"]),
            "trials": str(cfg.trials),
            "release_checks": str(described["release_checks"]).lower(),
            "vlmplan_version": vlmplan.__version__,
            "git_commit": git_commit(),
            "model_string": str(described.get("model_string", "")),
            "endpoint": str(described.get("endpoint", "")),
        }
        self.tags = {
            SCENARIO: scenario.key,
            LABEL: scenario.label,
            MODEL_LABEL: scenario.model_label,
            PLANNER_LABEL: scenario.planner_label,
            PAIR: scenario.pair_key,
            PID: str(self.pid),
            HOST: socket.gethostname(),
            CODE_VERSION: code_version_label(),
        }
        self.run_name = scenario.label
        self.scenario_run_id: str | None = None
        self._writer: Writer | None = None
        self._writer_lock = threading.Lock()  # one writer, whichever trial thread logs first
        self._recorded: dict[int, Any] | None = None  # recorded_trials, until a trial is logged

    def _open_experiment(self, name: str) -> tuple[Any, str]:
        return open_experiment(self.uri, name)

    def lock(self) -> contextlib.AbstractContextManager[None]:
        """Held while this job runs the scenario (see :func:`scenario_lock`)."""
        return scenario_lock(self.uri, self.experiment, self.scenario.key, self.scenario.label)

    # -- resume --------------------------------------------------------------------------------
    def _search(self, filter_string: str) -> list:
        return search_all_runs(self.client, self.experiment_id, filter_string)

    def recorded_trials(self) -> dict[int, Any]:
        """Trial index -> the latest finished trial run of this scenario. Searched once until
        this job records a trial: the job holds the scenario's lock, so no other writes one
        (the resume's three questions before the trials ask one search)."""
        if self._recorded is None:
            self._recorded = latest_by_trial(
                self._search(
                    f"tags.`{KIND}` = 'trial' and tags.`{SCENARIO}` = '{self.scenario.key}' "
                    "and attributes.status = 'FINISHED'"
                )
            )
        return self._recorded

    def done_trials(self) -> set[int]:
        """The trials a plain rerun skips: valid ones, and those the motion stack broke (a
        rerun would break them again); the service's and internal failures run again."""
        return {
            index
            for index, run in self.recorded_trials().items()
            if invalid_cause_of(run.data.tags) not in RETRIED_CAUSES
        }

    @property
    def code_version(self) -> str:
        return self.tags[CODE_VERSION]

    def other_code_versions(self) -> list[str]:
        """The code versions, other than this process's, that recorded this scenario's trials
        (a run recorded before versions were tagged counts as "unknown")."""
        mine = self.code_version
        seen = {
            run.data.tags.get(CODE_VERSION, "unknown") for run in self.recorded_trials().values()
        }
        return sorted(seen - {mine})

    def mark_orphans_killed(self) -> int:
        """Runs of this scenario left RUNNING by a process that is gone are marked KILLED (not
        counted). Called with the scenario lock held, so no live process of this machine is
        writing them; a run of a process still alive here is left alone."""
        runs = self._search(
            f"tags.`{SCENARIO}` = '{self.scenario.key}' and attributes.status = 'RUNNING'"
        )
        killed = 0
        for run in runs:
            if _process_alive(run.data.tags, self.pid):
                continue
            retrying(
                "mark killed",
                functools.partial(self.client.set_terminated, run.info.run_id, "KILLED"),
            )
            killed += 1
        return killed

    # -- writing -------------------------------------------------------------------------------
    def resume_or_start_scenario(self, rerun: bool) -> str:
        """Reopen this scenario's latest run (a resumed sweep), or start one. The job's attempt
        at the scenario is one more than the last job's: its trial runs are the latest of
        their initial conditions whatever the clocks say (:func:`vlmplan.store.run_order`)."""
        runs = self._search(
            f"tags.`{KIND}` = 'scenario' and tags.`{SCENARIO}` = '{self.scenario.key}'"
        )
        recorded = [*runs, *self.recorded_trials().values()]  # a deleted scenario run too
        self.tags[ATTEMPT] = str(1 + max((run_order(r)[0] for r in recorded), default=0))
        if not rerun and runs:
            run = max(runs, key=run_order)
            retrying(
                "reopen scenario run",
                lambda: self.client.update_run(run.info.run_id, status="RUNNING"),
            )
            tags = {k: self.tags[k] for k in (PID, HOST, ATTEMPT, CODE_VERSION)}
            retrying(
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
        return [from_mlflow(run) for _, run in sorted(self.recorded_trials().items())]

    def start_scenario(self) -> str:
        from mlflow.entities import Param

        tags = {KIND: "scenario", **self.tags, "mlflow.runName": self.run_name}
        run = retrying(
            "create scenario run",
            lambda: self.client.create_run(self.experiment_id, tags=tags, run_name=self.run_name),
        )
        run_id = run.info.run_id
        retrying(
            "log scenario params",
            lambda: self.client.log_batch(
                run_id, params=[Param(k, v) for k, v in self.params.items()]
            ),
        )
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "config.yaml"
            path.write_text(redact(OmegaConf.to_yaml(self.cfg, resolve=True)), encoding="utf-8")
            retrying("log config", lambda: self.client.log_artifact(run_id, str(path)))
        self.scenario_run_id = run_id
        return run_id

    def log_trial(self, record: TrialRecord, files: Iterable[Path]) -> None:
        """Record a finished trial as a nested trial run: tags, params, metrics and ``files``
        (the ``trial.json`` and images the job wrote; no other file of their folder) as its
        artifacts. The writing happens on the job's writer thread; :meth:`flush` waits for
        it. Trial threads that finish together share one writer: with two, a trial handed to
        the one :meth:`flush` does not wait for could still be unwritten when the scenario's
        outcomes are searched (its older record then counted)."""
        with self._writer_lock:
            if self._writer is None:
                self._writer = Writer(self._write_trial)
            writer = self._writer
            self._recorded = None
        writer.submit(record, tuple(files))

    def flush(self) -> None:
        """Every trial handed to :meth:`log_trial` is in the store (or its failure raised)."""
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        """End the writer thread (after the trials handed over are written)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def _write_trial(self, record: TrialRecord, files: tuple[Path, ...]) -> str:
        """One nested trial run, in four store calls: the run with its tags, its metrics and
        params in one batch, its files, its end."""
        from mlflow.entities import Metric, Param

        assert self.scenario_run_id is not None
        now = int(time.time() * 1000)
        trial_tags, values, violations = to_mlflow(record)
        tags = {
            **trial_tags,
            **self.tags,
            PARENT: self.scenario_run_id,
            "mlflow.runName": f"{self.run_name}/{record.trial:02d}",
        }
        metrics = [Metric(k, v, now, 0) for k, v in values.items()]
        metrics += [Metric("violations", v, now, step) for step, v in enumerate(violations)]
        run = retrying(
            "create trial run",
            lambda: self.client.create_run(
                self.experiment_id, tags=tags, run_name=tags["mlflow.runName"]
            ),
        )
        run_id = run.info.run_id
        try:
            retrying(
                "log trial",
                lambda: self.client.log_batch(
                    run_id,
                    metrics=metrics,
                    params=[Param(k, v) for k, v in self.params.items()],
                ),
            )
            with _staged(files) as staged:  # one upload of exactly these files
                retrying("log trial artifacts", lambda: self.client.log_artifacts(run_id, staged))
            retrying("finish trial run", lambda: self.client.set_terminated(run_id, "FINISHED"))
        except BaseException:
            if not store_gave_up():
                retrying("fail trial run", lambda: self.client.set_terminated(run_id, "FAILED"))
            raise
        return run_id

    def finish_scenario(self, metrics: ScenarioMetrics) -> None:
        from mlflow.entities import Metric

        self.flush()
        run_id = self.scenario_run_id
        assert run_id is not None
        now = int(time.time() * 1000)
        attempt = int(self.tags.get(ATTEMPT, "0"))
        values = {k: v for k, v in metrics.as_dict().items() if v is not None}
        retrying(
            "log scenario metrics",
            lambda: self.client.log_batch(
                run_id,
                # step = the job's attempt: MLflow shows the value of the highest step, so the
                # latest job's metrics stand whatever the clocks say
                metrics=[Metric(k, metric_shown(v), now, attempt) for k, v in values.items()],
            ),
        )
        retrying(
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
        if run_id is not None and not store_gave_up():  # a store gone: left RUNNING, then KILLED
            retrying("fail scenario run", lambda: self.client.set_terminated(run_id, "FAILED"))


@dataclasses.dataclass(frozen=True)
class _SetUp:
    """An experiment this process has set up: its store's client, its id, and the tags it
    made sure of."""

    client: Any
    experiment_id: str
    tags: dict[str, str]


_SET_UP: dict[tuple[str, str], _SetUp] = {}  # (store URI, experiment) -> what was set up


def open_experiment(uri: str, name: str) -> tuple[Any, str]:
    """A client of the store and the experiment's id, made (with the study's tags and view)
    if it is not there; the tags an older store lacks are added. Done once per process,
    store and experiment (a launcher's worker runs many jobs; MLflow keeps the store open
    for the process), and again only for tags this process has not made sure of (a
    plug-in's metric, registered since). The recorder process does it ahead of the job's
    first call (``vlmplan.recorder``)."""
    wanted = experiment_tags()
    known = _SET_UP.get((uri, name))
    if known is not None and known.tags == wanted:
        return known.client, known.experiment_id
    # The first use of a SQLite store creates its schema; two processes doing that at once
    # collide (MLflow's migrations are not concurrent-safe), so they take turns.
    with store_init_lock(uri):
        client = known.client if known is not None else open_client(uri)
        experiment_id = _set_up_experiment(client, uri, name, wanted)
    _SET_UP[(uri, name)] = _SetUp(client, experiment_id, wanted)
    return client, experiment_id


def _set_up_experiment(client: Any, uri: str, name: str, wanted: dict[str, str]) -> str:
    """The experiment's id: made with the ``wanted`` tags if it is not there, else given the
    ones it lacks and the view grown to this code's (a store made before these tags existed,
    a metric registered since)."""
    experiment = retrying("get experiment", lambda: client.get_experiment_by_name(name))
    if experiment is None:
        try:
            return str(
                retrying(
                    "create experiment",
                    lambda: client.create_experiment(
                        name, artifact_location=artifact_location(uri, name), tags=wanted
                    ),
                )
            )
        except Exception as err:  # made meanwhile by another process (a tracking server's)
            if getattr(err, "error_code", None) != "RESOURCE_ALREADY_EXISTS":
                raise
            experiment = retrying("get experiment", lambda: client.get_experiment_by_name(name))
            if experiment is None:
                raise
    missing = {k: v for k, v in wanted.items() if k not in experiment.tags}
    grown = grown_view(experiment.tags.get(VIEW_TAG))
    if grown is not None:  # a metric registered since (a plug-in's): its column too
        missing[VIEW_TAG] = grown
    for key, value in missing.items():
        retrying(
            "tag experiment",
            functools.partial(client.set_experiment_tag, experiment.experiment_id, key, value),
        )
    return str(experiment.experiment_id)


@contextlib.contextmanager
def _staged(files: tuple[Path, ...]) -> Iterator[str]:
    """A temporary folder holding ``files`` (hard links where the file system allows, else
    copies) and nothing else."""
    with tempfile.TemporaryDirectory(prefix="vlmplan-upload-") as staged:
        for path in files:
            try:
                os.link(path, Path(staged) / path.name)
            except OSError:
                shutil.copyfile(path, Path(staged) / path.name)
        yield staged


def artifact_location(uri: str, experiment: str) -> str | None:
    """Where a new experiment of a SQLite store keeps its artifacts: ``mlruns/<experiment>``
    beside the database, as a file URI (MLflow's own default, ``./mlruns`` of the working
    directory as a bare path, reads a folder named ``pct%41x`` as ``pctAx``). A server
    decides for itself (None)."""
    import urllib.parse

    path = sqlite_path(uri)
    if path is None:
        return None
    folder = path.resolve().parent / "mlruns"
    return folder.as_uri() + "/" + urllib.parse.quote(experiment, safe="")


def _tag(key: str, value: str) -> Any:
    from mlflow.entities import RunTag

    return RunTag(key, value)


def _process_alive(tags: dict[str, str], own_pid: int) -> bool:
    """Whether the process that wrote a run is still running on this machine (``own_pid``:
    the job's, which holds the scenario's lock)."""
    if tags.get(HOST) != socket.gethostname() or not tags.get(PID, "").isdigit():
        return False
    pid = int(tags[PID])
    if pid == own_pid:
        return False  # this process holds the lock: a run of its own left RUNNING is dead
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
