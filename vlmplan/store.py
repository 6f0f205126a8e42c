"""The MLflow store, for every part that reads or writes it: where it is, how to wait for it,
how trial runs map to trial outcomes and records. mlflow is imported on first use only.

- **Where**: :func:`resolve_uri`, one precedence for the pipeline, replay and the analysis.
- **Waiting**: :func:`retrying` (from :mod:`vlmplan.retry`, where the wait budget and what is
  transient are) retries known-transient failures only (a locked SQLite store, a busy or
  unreachable server), with jittered back-off; :func:`check_store` fails in seconds
  on a server that does not answer; :func:`file_lock` serialises what MLflow cannot do
  concurrently (creating a SQLite schema) and one scenario per store (:func:`scenario_lock`).
- **Mapping**: :func:`to_mlflow` (a trial record's tags and metrics) and :func:`from_mlflow` (a
  trial run's outcome) are each other's inverse; :func:`trial_records` downloads the records.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import os
import shutil
import sqlite3
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from vlmplan.locks import file_lock as file_lock  # the locks: vlmplan.locks
from vlmplan.locks import scenario_lock as scenario_lock
from vlmplan.locks import store_init_lock
from vlmplan.metrics import TrialOutcome, record_values, trial_values
from vlmplan.records import TrialMetrics, TrialRecord
from vlmplan.retry import WAIT_S as WAIT_S  # the waits and the one retry loop: vlmplan.retry
from vlmplan.retry import configure_waits as configure_waits
from vlmplan.retry import retrying as retrying
from vlmplan.retry import store_gave_up as store_gave_up
from vlmplan.text import safe_text, text_bytes
from vlmplan.uris import credentials, redact, sqlite_path
from vlmplan.uris import resolve_uri as resolve_uri  # where the store is: vlmplan.uris
from vlmplan.uris import store_exists as store_exists
from vlmplan.user_cache import cache_home

log = logging.getLogger(__name__)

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
ATTEMPT, CODE_VERSION = "vlmplan.attempt", "vlmplan.code_version"
# A valid trial's failure class (vlmplan.failures; "" for an invalid trial), its kind and detail.
FAILURE, FAILURE_KIND, FAILURE_DETAIL = (
    "vlmplan.failure",
    "vlmplan.failure_kind",
    "vlmplan.failure_detail",
)
PARENT = "mlflow.parentRunId"


class TrackingError(RuntimeError):
    """The MLflow store cannot be used (it does not answer, or it went away): the job stops,
    naming the store; the trial records already written stay on disk."""


class RemoteError(RuntimeError):
    """An error raised in the recorder process (``vlmplan.recorder``) whose class the job's
    process does not import: its type's name, its message, and whether it came out of the
    store."""

    def __init__(self, type_name: str, message: str, store: bool) -> None:
        super().__init__(message)
        self.type_name, self.store = type_name, store

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self.type_name, str(self), self.store))


def error_name(err: BaseException) -> str:
    """The name of an error's type (for a :class:`RemoteError`, the one raised remotely)."""
    return err.type_name if isinstance(err, RemoteError) else type(err).__name__


def from_store(err: BaseException) -> bool:
    """Whether an error came out of MLflow or its connection (a trial's own errors are caught
    in the trial)."""
    if isinstance(err, RemoteError):
        return err.store
    import requests
    import sqlalchemy.exc  # MLflow's alone here: the project's own SQLite files use sqlite3
    from mlflow.exceptions import MlflowException

    kinds = (
        TrackingError,
        MlflowException,
        requests.exceptions.RequestException,
        sqlalchemy.exc.SQLAlchemyError,
    )
    seen: BaseException | None = err
    for _ in range(8):
        if isinstance(seen, kinds):
            return True
        seen = seen.__cause__ or seen.__context__ if seen is not None else None
    return False


def store_failure(uri: str, err: BaseException) -> str:
    """What to say of a store that failed: its URI and the error, passwords hidden."""
    if isinstance(err, TrackingError):  # says so itself, naming the store
        return redact(str(err))
    return (
        f"the MLflow store at {redact(uri)} failed or did not answer: "
        f"{error_name(err)}: {redact(str(err))[:300]}"
    )


SQLITE_HEADER = b"SQLite format 3\x00"


def sqlite_problem(path: Path) -> str | None:
    """What makes an existing ``path`` no SQLite database: a folder, or a file of another kind
    (MLflow would retry opening it for a minute and a half, then raise)."""
    if path.is_dir():
        return "it is a folder"
    try:
        with path.open("rb") as f:
            head = f.read(len(SQLITE_HEADER))
    except OSError as err:
        return f"it cannot be read ({err.strerror or err})"
    return None if not head or head == SQLITE_HEADER else "it is not an SQLite database"


def sqlite_tables(path: Path, timeout_s: float = 1.0) -> set[str] | None:
    """The tables of the SQLite file ``path``, read only (a reader must not make MLflow's in an
    empty file or another program's database); None when that cannot be told now (the file is
    locked by a writer, or cannot be opened): MLflow's own calls then wait or fail as usual."""
    try:
        uri = f"{path.resolve().as_uri()}?mode=ro"
        with contextlib.closing(sqlite3.connect(uri, uri=True, timeout=timeout_s)) as db:
            rows = db.execute("select name from sqlite_master where type = 'table'").fetchall()
    except sqlite3.Error:
        return None
    return {str(name) for (name,) in rows}


def scenario_unrecorded(uri: str, key: str, timeout_s: float = 0.2) -> bool:
    """True only where it is certain, without MLflow, that no run of the store at ``uri``
    carries the scenario ``key``: a SQLite file not there yet, or one whose ``tags`` table
    (MLflow's schema) holds no such tag, read only. False where a run may (a server's store, a
    file locked by a writer, without MLflow's tables, or unreadable): MLflow is asked then."""
    path = sqlite_path(uri)
    if path is None:
        return False
    if not path.exists():
        return not path.is_symlink()  # a link to nowhere: MLflow says what it makes of it
    try:
        uri_ro = f"{path.resolve().as_uri()}?mode=ro"
        with contextlib.closing(sqlite3.connect(uri_ro, uri=True, timeout=timeout_s)) as db:
            row = db.execute(
                "select 1 from tags where key = ? and value = ? limit 1", (SCENARIO, key)
            ).fetchone()
    except sqlite3.Error:
        return False
    return row is None


def foreign_tables(path: Path) -> str | None:
    """Another program's tables in the SQLite file ``path`` (none of them MLflow's), named; None
    for an MLflow store, an empty file, or one that cannot be read now."""
    tables = sqlite_tables(path) if path.exists() else None
    if not tables or "experiments" in tables:
        return None
    return ", ".join(sorted(tables)[:5]) + (", ..." if len(tables) > 5 else "")


def check_store(uri: str, timeout_s: float = 5.0, wait_s: float = WAIT_S) -> None:
    """Before the first trial: a tracking server must answer within seconds (within
    ``wait_s`` where that is shorter), else :class:`TrackingError` naming it; a SQLite path
    that is there must be an SQLite file. Sets the wait budget of every later call
    (:func:`configure_waits`). Credentials in the URI (``http://user:pass@host``) are sent as
    basic authentication and never shown."""
    configure_waits(uri, wait_s)
    path = sqlite_path(uri)
    problem = sqlite_problem(path) if path is not None and path.exists() else None
    if problem is not None:
        raise TrackingError(
            f"the MLflow store {redact(uri)} cannot be used: {problem}; point tracking.uri "
            "(--tracking-uri, MLFLOW_TRACKING_URI) at an MLflow SQLite file, a new one, or a "
            "tracking server"
        )
    if not uri.startswith(("http://", "https://")):
        return
    timeout_s = min(timeout_s, wait_s)
    import base64
    import urllib.error
    import urllib.request

    bare, user, password = credentials(uri)
    request = urllib.request.Request(bare.rstrip("/") + "/health")
    user = user or os.environ.get("MLFLOW_TRACKING_USERNAME")
    password = password or os.environ.get("MLFLOW_TRACKING_PASSWORD")
    if user or password:
        token = base64.b64encode(f"{user or ''}:{password or ''}".encode()).decode()
        request.add_header("Authorization", f"Basic {token}")
    try:
        urllib.request.urlopen(request, timeout=timeout_s).close()
    except urllib.error.HTTPError:
        return  # it answered (a 401 is the store's to say, on the first real call)
    except (urllib.error.URLError, OSError, ValueError) as err:
        reason = redact(str(getattr(err, "reason", err)))
        raise TrackingError(
            f"the MLflow tracking server at {redact(uri)} does not answer ({reason}); start it, "
            "or point tracking.uri (--tracking-uri, MLFLOW_TRACKING_URI) at a store that exists"
        ) from None


def search_all_runs(client: Any, experiment_id: str, filter_string: str) -> list:
    """Every active run of the experiment that matches, page by page, retried on a busy store."""
    from mlflow.entities import ViewType

    runs: list = []
    token: str | None = None
    while True:
        page = retrying(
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


_reader_wait_s = [WAIT_S]


def set_reader_wait(wait_s: float) -> None:
    """The wait budget of the readers (:func:`open_experiment`) of this process: the analysis
    commands' ``--wait-s``."""
    _reader_wait_s[0] = wait_s


def open_experiment(uri: str, name: str) -> tuple[Any, str | None]:
    """A client of the store and the experiment's id (None if there is none), for readers;
    their waits on the store have the readers' budget (:func:`set_reader_wait`, else
    ``tracking.wait_s``'s default), and a server must answer its health check first
    (:func:`check_store`)."""
    from mlflow.tracking import MlflowClient

    check_store(uri, wait_s=_reader_wait_s[0])  # a server that does not answer: in seconds
    path = sqlite_path(uri)
    with store_init_lock(uri):  # never read a store that another process is creating
        tables = sqlite_tables(path) if path is not None and path.exists() else None
        if tables is not None and "experiments" not in tables:
            raise TrackingError(
                f"no MLflow store in {redact(uri)}: the file holds no MLflow tables (an empty "
                "file, or another program's database); it is left as it is"
            )
        client = MlflowClient(tracking_uri=uri)
        experiment = retrying("get experiment", lambda: client.get_experiment_by_name(name))
    return client, experiment.experiment_id if experiment is not None else None


def open_client(uri: str) -> Any:
    """A client of the store, with its schema made if there was none (never beside another
    program's tables); called with :func:`store_init_lock` held. A new SQLite store is a copy
    of an empty one that MLflow made once for this user (:func:`schema_template`: MLflow's
    migrations take over a second), else MLflow makes it and the copy is kept for the next
    one."""
    from mlflow.tracking import MlflowClient

    path = sqlite_path(uri)
    foreign = foreign_tables(path) if path is not None else None
    if foreign is not None:  # MLflow would add its tables beside them
        raise TrackingError(
            f"the MLflow store {redact(uri)} cannot be used: it is another program's database "
            f"(tables {foreign}); point tracking.uri at an MLflow SQLite file or a new one"
        )
    new = path if path is not None and not path.exists() else None
    seeded = new is not None and _seed(new)
    client = MlflowClient(tracking_uri=uri)  # opens the store: MLflow checks its schema
    if new is not None and not seeded:
        _keep_template(new)
    return client


def schema_template() -> Path:
    """Where an empty SQLite store of this MLflow is kept: ``mlflow-schema/`` in the user's
    cache folder (:func:`vlmplan.user_cache.cache_home`), one file per MLflow version and set of
    migrations."""
    import mlflow

    migrations = Path(mlflow.__file__).parent / "store" / "db_migrations" / "versions"
    names = "\n".join(sorted(p.name for p in migrations.glob("*.py")))
    digest = hashlib.sha256(names.encode()).hexdigest()[:16]
    return cache_home() / "mlflow-schema" / f"{mlflow.__version__}-{digest}.db"


def _seed(path: Path) -> bool:
    """Put a copy of the empty store at ``path`` (never over a file): whether it did."""
    template = schema_template()
    staged = path.with_name(f".{path.name}.{os.getpid()}.seed")
    try:
        shutil.copyfile(template, staged)
        os.link(staged, path)  # fails if a file appeared there: that one stays
        return True
    except OSError as err:
        log.debug("store not seeded from %s: %s", template, err)
        return False
    finally:
        staged.unlink(missing_ok=True)


def _keep_template(path: Path) -> None:
    """Keep a copy of the store MLflow just made, less its Default experiment (MLflow makes
    that one on opening a store without it, with this store's artifact folder and time)."""
    template = schema_template()
    staged = template.with_name(f"{template.name}.{os.getpid()}.tmp")
    try:
        template.parent.mkdir(parents=True, exist_ok=True)
        made, copy = sqlite3.connect(path), sqlite3.connect(staged)
        with contextlib.closing(made), contextlib.closing(copy):
            made.backup(copy)
            copy.execute("DELETE FROM experiments WHERE experiment_id = 0")
            copy.commit()
        os.replace(staged, template)
    except (OSError, sqlite3.Error) as err:
        log.debug("no store template kept at %s: %s", template, err)
        staged.unlink(missing_ok=True)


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


def to_mlflow(record: TrialRecord) -> tuple[dict[str, str], dict[str, float], list[float]]:
    """A trial record as a trial run: its tags, its metrics, and its per-plan violation counts
    (the ``violations`` metric, one step per plan). :func:`from_mlflow` reads them back."""
    first = record.queries[0].response if record.queries else None
    tags = {
        KIND: "trial",
        TRIAL: str(record.trial),
        VALID: str(record.valid).lower(),
        REASON: safe_text(record.invalid_reason),  # may quote a server's text
        CAUSE: record.invalid_cause,
        FIRST_FROM: record.first_plan_from[:250],
        FIRST_ANSWER: hashlib.sha256(text_bytes(first)).hexdigest()[:16] if first else "",
    }
    failure = record.failure
    tags[FAILURE] = failure.primary if failure else ""
    tags[FAILURE_KIND] = failure.kind if failure else ""
    tags[FAILURE_DETAIL] = safe_text(failure.detail)[:250] if failure else ""
    # The metrics: every registered trial value (vlmplan.metrics.trial_values), in order.
    return tags, record_values(record), [float(v) for v in record.metrics.violations]


def from_mlflow(run: Any) -> TrialOutcome:
    """What the scenario rates need of a trial run (the inverse of :func:`to_mlflow`)."""
    tags = run.data.tags
    values = {v.name: run.data.metrics.get(v.name, v.missing) for v in trial_values()}

    def count(name: str) -> int:
        return int(values[name] or 0)

    return TrialOutcome(
        int(tags[TRIAL]),
        tags.get(VALID) == "true",
        TrialMetrics(
            goal_achieved=bool(values["goal_achieved"]),
            task_completed=bool(values["task_completed"]),
            final_plan_correct=bool(values["final_plan_correct"]),
            violations=(),
            positive_corrections=count("positive_corrections"),
            possible_positive_corrections=count("possible_positive_corrections"),
            negative_corrections=count("negative_corrections"),
            possible_negative_corrections=count("possible_negative_corrections"),
        ),
        invalid_cause_of(tags),
        values,
    )


def run_order(run: Any) -> tuple[int, int, str]:
    """Oldest first, by what no clock can reorder: the job's attempt at its scenario (one more
    than the last job's, counted in the store), then start time, then id. Runs recorded before
    attempts were counted are attempt 0."""
    attempt = run.data.tags.get(ATTEMPT, "0")
    return (int(attempt) if attempt.isdigit() else 0, run.info.start_time or 0, run.info.run_id)


def latest_by_trial(runs: list) -> dict[int, Any]:
    """Trial index -> the latest finished trial run of that initial condition."""
    out: dict[int, Any] = {}
    for run in sorted(runs, key=run_order):
        out[int(run.data.tags[TRIAL])] = run
    return out


def finished_trial_runs(
    client: Any, experiment_id: str, scenarios: Iterable[str] | None = None
) -> dict[str, list]:
    """Scenario key -> its finished trial runs (optionally of the given keys only); runs
    recorded without a key are left out, with a warning."""
    wanted = set(scenarios) if scenarios is not None else None
    by_scenario: dict[str, list] = {}
    unkeyed = 0
    for run in search_all_runs(
        client, experiment_id, f"tags.`{KIND}` = 'trial' and attributes.status = 'FINISHED'"
    ):
        key = run.data.tags.get(SCENARIO)
        unkeyed += not key
        if key and (wanted is None or key in wanted):
            by_scenario.setdefault(key, []).append(run)
    if unkeyed:
        log.warning(
            "%d trial run(s) have no scenario key (recorded by an older vlmplan) and are left "
            "out; run their sweeps again to include them",
            unkeyed,
        )
    return by_scenario


# MLflow draws a "Downloading artifacts" bar on stderr for each download (a report drew eight).
PROGRESS_BAR = "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"


def download_artifact(client: Any, run_id: str, path: str, dst: str) -> str:
    """``client.download_artifacts`` without MLflow's progress bar: the process's downloads
    stay quiet from the first one on, unless the environment sets :data:`PROGRESS_BAR`."""
    os.environ.setdefault(PROGRESS_BAR, "false")  # read by MLflow at each download
    return str(client.download_artifacts(run_id, path, dst))


def trial_records(client: Any, runs: Iterable[Any]) -> Iterator[tuple[Any, TrialRecord]]:
    """Each run with its ``trial.json``, downloaded and read as a :class:`TrialRecord`."""
    with tempfile.TemporaryDirectory() as tmp:
        for run in runs:
            path = retrying(
                "download trial record",
                functools.partial(download_artifact, client, run.info.run_id, "trial.json", tmp),
            )
            yield run, TrialRecord.from_dict(json.loads(Path(path).read_text(encoding="utf-8")))
