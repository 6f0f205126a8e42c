"""A job's MLflow records written by a process of their own (``tracking.recorder``).

Importing mlflow and opening its store take 3 to 4 s of the interpreter (``import mlflow``
alone 2.4 to 2.8 s here), which a job's own thread would otherwise spend before its first
trial, and a trial thread's records hold the interpreter lock while SQLAlchemy writes them.
The recorder is a child process, started as soon as the job's config is checked
(:func:`start`), that imports mlflow on the other core while the job builds its model, scene
and renderer. The job then talks to it through a :class:`RemoteTracker`, which has the
:class:`vlmplan.tracking.Tracker` methods a job calls: each call is sent to the child, which
runs it on a ``Tracker`` of its own and answers. The records are the same as a job's own
``Tracker`` makes (the runs' ``vlmplan.pid`` names the job's process, not the child).

- One child per process, reused by the later jobs of a launcher's worker (as a ``Tracker``'s
  store and experiment are set up once per process).
- The scenario's lock is taken by the job (:meth:`RemoteTracker.lock`), as with a ``Tracker``.
- The child's log records are handed to the job's loggers (its log file and console).
- An error of the child's that pickles as itself is raised as itself (:class:`TrackingError`
  among them); any other as :class:`RemoteError`, with its type's name, its message and whether
  it came out of the store (:func:`vlmplan.store.from_store`).
- The child ignores Ctrl-C (the job handles it and marks the scenario run FAILED through
  it). When the job's process ends, or dies, the child reads the end of its input and exits
  at once: records the job had not flushed are not written, as they would not be by a job
  killed with its own ``Tracker``.

``tracking.recorder=auto`` (the default) uses it for a job started by ``python -m vlmplan``
(and its launchers' workers); a job run as a library call (``vlmplan.run.run_scenario``)
records in its own process. With ``budget.usd`` set, records are written in the job's
process (the budget's gate reads the store there). ``inline`` never uses it; ``process``
also for library calls.
"""

from __future__ import annotations

import atexit
import contextlib
import itertools
import logging
import os
import pickle
import signal
import struct
import subprocess
import sys
import threading
from collections.abc import Iterable
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

if TYPE_CHECKING:  # the rest is imported where used: `python -m vlmplan` starts the recorder
    from omegaconf import DictConfig  # before it imports Hydra, and the recorder imports mlflow

    from vlmplan.scenario import Scenario

log = logging.getLogger(__name__)
MODES = ("auto", "process", "inline")
_HEADER = struct.Struct("!Q")


def _send(stream: IO[bytes], message: Any) -> None:
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)) + data)
    stream.flush()


def _receive(stream: IO[bytes]) -> Any:
    """The next message, or None at the end of the stream."""
    header = stream.read(_HEADER.size)
    if len(header) < _HEADER.size:
        return None
    (size,) = _HEADER.unpack(header)
    data = stream.read(size)
    if len(data) < size:
        return None
    return pickle.loads(data)


class Recorder:
    """The child process and the calls to it, one at a time (the trial threads share it).

    A thread of its own reads the child's answers as they come and hands each to the call
    waiting for it: the child never waits on a full pipe (the answers to posted calls, and the
    log lines they carry, are read at once), and a call interrupted while it waits (Ctrl-C)
    leaves the stream sound, its answer read and dropped when it comes."""

    def __init__(self) -> None:
        package_root = str(Path(__file__).resolve().parents[1])
        path = os.environ.get("PYTHONPATH")
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (package_root, path) if p))
        # not `-m`, which puts the current folder first on sys.path: started from another
        # checkout's folder, the child would run that checkout's vlmplan
        start = f"import sys; sys.path[0] = {package_root!r}; import vlmplan.recorder; "
        start += "vlmplan.recorder.main()"
        self.process = subprocess.Popen(
            [sys.executable, "-c", start],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
        )
        self.owner = os.getpid()  # a process forked from this one has none of its own
        self.lock = threading.Lock()
        self.sequence = 0
        self.broken: str | None = None  # why no further call can be made
        self._answers = threading.Condition()
        self._waiting: dict[int, tuple[bool, Any] | None] = {}  # by sequence: its answer, once in
        self._ended: str | None = None  # how the child's answers ended
        threading.Thread(target=self._read, name="recorder-answers", daemon=True).start()

    def _read(self) -> None:
        """The child's answers, each handed to its call (or dropped: a posted call's, or an
        interrupted one's), its log lines to the job's loggers, until its output ends."""
        assert self.process.stdout is not None
        while True:
            try:
                answer = _receive(self.process.stdout)
            except Exception as err:  # a stream that cannot be read further
                log.debug("recorder: its answers cannot be read: %s", err)
                answer = None
            if answer is None:
                break
            sequence, ok, value, records = answer
            _emit(records)
            with self._answers:
                if sequence in self._waiting:
                    self._waiting[sequence] = (ok, value)
                    self._answers.notify_all()
        try:
            code: int | None = self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            code = None
        with self._answers:
            self._ended = f"exit {code}"
            self._answers.notify_all()

    def call(self, method: str, *args: Any) -> Any:
        """Run ``method`` in the child and return its answer (or raise its error)."""
        from vlmplan.store import TrackingError

        with self.lock:
            if self.broken is not None:
                raise TrackingError(f"the MLflow recorder process cannot be used: {self.broken}")
            self.sequence += 1
            mine = self.sequence
            with self._answers:
                self._waiting[mine] = None
            try:
                try:
                    assert self.process.stdin is not None
                    _send(self.process.stdin, (mine, method, args, False))
                except (BrokenPipeError, OSError) as err:
                    self.broken = f"{type(err).__name__}: {err}"
                    raise TrackingError(
                        f"the MLflow recorder process cannot be used: {err}"
                    ) from err
                except BaseException:  # Ctrl-C while writing: part of a message may have gone
                    self.broken = f"a call ({method}) was interrupted"
                    raise
                with self._answers:  # Ctrl-C while waiting: the answer is dropped when it comes
                    while self._waiting[mine] is None and self._ended is None:
                        self._answers.wait()
                    answer = self._waiting[mine]
                if answer is None:
                    self.broken = f"it ended ({self._ended})"
                    raise TrackingError(
                        f"the MLflow recorder process ended ({self._ended}) during {method}"
                    )
            finally:
                with self._answers:
                    del self._waiting[mine]
        ok, value = answer
        if not ok:
            raise value
        return value

    def post(self, method: str, *args: Any) -> None:
        """Send a call without waiting for its answer (it is read and dropped; an error it
        raised is raised again by the call that needs what it did)."""
        with self.lock:
            if self.broken is not None:
                return
            self.sequence += 1
            try:
                assert self.process.stdin is not None
                _send(self.process.stdin, (self.sequence, method, args, True))
            except (BrokenPipeError, OSError) as err:
                self.broken = f"{type(err).__name__}: {err}"

    def close(self) -> None:
        """End the child: its input closed, it exits; at once if it was never sent anything
        (it may still be importing mlflow, and has nothing to write). Nothing in a process
        forked from its owner's (the pipes are the owner's)."""
        if os.getpid() != self.owner:
            return
        if self.sequence == 0:
            self.process.kill()
        with contextlib.suppress(OSError, ValueError):
            if self.process.stdin is not None:
                self.process.stdin.close()
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()


_recorder: Recorder | None = None
_recorder_lock = threading.Lock()
_ids = itertools.count(1)  # the jobs' trackers in the child, by this process's numbers
_command = False  # this process runs a job of `python -m vlmplan`: auto means the recorder
SINGLE_JOB_REFUSES = ("-m", "--multirun", "hydra.mode=multirun", "--cfg", "-c", "--help", "-h",
                      "--hydra-help", "--info", "-i", "--shell-completion", "-sc")  # fmt: skip
ARGV_OFF = ("tracking.enabled=false", "tracking.recorder=inline", "estimate=true",
            "estimate.enabled=true", "estimate.out=", "budget.usd=")  # fmt: skip


def wanted(cfg: DictConfig, started_here: bool) -> bool:
    """Whether a job of ``cfg`` records through the recorder process: ``process``, or
    ``auto`` in a job of the command (:func:`start`); never with ``budget.usd``."""
    mode = str(cfg.tracking.get("recorder", "auto"))
    if not cfg.tracking.enabled or cfg.budget.usd is not None or mode == "inline":
        return False
    return mode == "process" or started_here


def early(argv: list[str]) -> None:
    """Start the recorder before Hydra composes the config, for a command that runs one job
    here whose overrides keep its records on (about a second before :func:`start` could):
    :func:`start` lets it go if the composed config wants none. A sweep's jobs start their
    own (its launcher's workers run them; the basic launcher's process starts one at its
    first job)."""
    lowered = [a.lower().lstrip("+~") for a in argv]
    if any(a in SINGLE_JOB_REFUSES for a in lowered):
        return
    if any(a.startswith(ARGV_OFF) and not a.endswith(("=null", "=none")) for a in lowered):
        return
    recorder()


def start(cfg: DictConfig) -> None:
    """A job of the command, its config checked: this process's recorder started (or kept, if
    :func:`early` started it) if a job of ``cfg`` records through one, else let go."""
    global _command
    _command = True
    if wanted(cfg, started_here=True):
        recorder()
    else:
        let_go()


def prepare(cfg: DictConfig) -> None:
    """The job's store checked and opened, and its experiment set up, by the recorder ahead of
    the job's first call (while the job builds its scene): once nothing in the job's config or
    its model's can stop it before its trials, so a refused command leaves no store made."""
    if _recorder is None or not wanted(cfg, started_here=_command):
        return
    from vlmplan.uris import resolve_uri

    uri = resolve_uri(cfg.tracking.uri)
    plugins = list(cfg.get("plugins") or ())
    _recorder.post("prepare", _setting(), uri, str(cfg.tracking.experiment),
                   float(cfg.tracking.wait_s), plugins)  # fmt: skip


def let_go() -> None:
    """End this process's recorder, if it has one (a command that turned out to record
    nothing: an estimate, tracking off)."""
    global _recorder
    with _recorder_lock:
        if _recorder is not None:
            _recorder.close()
            _recorder = None


def started() -> bool:
    """Whether this process runs the command's jobs (:func:`start` was called): ``auto`` then
    means the recorder. A library call's process keeps its own records."""
    return _command


def recorder() -> Recorder:
    """This process's recorder, started on first use."""
    global _recorder
    with _recorder_lock:
        if _recorder is not None and _recorder.owner != os.getpid():
            _recorder = None  # forked: the parent's, whose pipes it must not use
        if _recorder is None or _recorder.broken is not None:
            if _recorder is not None:
                _recorder.close()
            _recorder = Recorder()
            atexit.register(_recorder.close)
        return _recorder


def _setting() -> dict[str, Any]:
    """What the child takes from the job's process for each job: its folder, environment
    and process id."""
    return {"cwd": os.getcwd(), "environ": dict(os.environ), "pid": os.getpid()}


class RemoteTracker:
    """A job's :class:`vlmplan.tracking.Tracker`, in the recorder process."""

    def __init__(self, cfg: DictConfig, scenario: Scenario, described: dict[str, Any]) -> None:
        from omegaconf import OmegaConf

        from vlmplan.uris import register_uri_secrets, resolve_uri

        self.uri = resolve_uri(cfg.tracking.uri)
        register_uri_secrets(self.uri)
        self.experiment = str(cfg.tracking.experiment)
        self.scenario = scenario
        self._recorder = recorder()
        self._run_id: str | None = None
        # resolved here: the child has no Hydra config for ${hydra:...}, and no other folder
        config = OmegaConf.to_container(cfg, resolve=True)
        self._id = next(_ids)
        # sent, not waited for: the child opens the store while the job goes on; an error it
        # met is raised by the first call that waits
        self._recorder.post("open", self._id, config, scenario, described, _setting())

    def _call(self, method: str, *args: Any) -> Any:
        return self._recorder.call("tracker", self._id, method, args)

    @property
    def code_version(self) -> str:
        return str(self._call("code_version"))

    @property
    def scenario_run_id(self) -> str | None:
        if self._run_id is None:
            found = self._call("scenario_run_id")
            self._run_id = None if found is None else str(found)
        return self._run_id

    def begin_unasked(self, rerun: bool) -> bool:
        """Start the scenario run without waiting for the store, where nothing can be
        recorded under the scenario's key (:func:`vlmplan.store.scenario_unrecorded`, read
        with the scenario's lock held, so no other job adds one): no trial to skip, no run
        left RUNNING, no other code version. True if so; the scenario run is then started by
        the child when it is ready, and the trials run meanwhile. Only for a model whose
        queries cost nothing (``queries_free``: none is paid for before the store is known to
        work); the job asks (:func:`vlmplan.run._todo`)."""
        from vlmplan.store import scenario_unrecorded

        if not scenario_unrecorded(self.uri, self.scenario.key):
            return False
        self._recorder.post("tracker", self._id, "resume_or_start_scenario", (rerun,))
        return True

    def lock(self) -> contextlib.AbstractContextManager[None]:
        """Held by the job while it runs the scenario (:func:`vlmplan.store.scenario_lock`)."""
        from vlmplan.locks import scenario_lock

        return scenario_lock(self.uri, self.experiment, self.scenario.key, self.scenario.label)

    def mark_orphans_killed(self) -> int:
        return int(self._call("mark_orphans_killed"))

    def other_code_versions(self) -> list[str]:
        return list(self._call("other_code_versions"))

    def done_trials(self) -> set[int]:
        return set(self._call("done_trials"))

    def resume_or_start_scenario(self, rerun: bool) -> str:
        self._run_id = str(self._call("resume_or_start_scenario", rerun))
        return self._run_id

    def log_trial(self, record: Any, files: Iterable[Path]) -> None:
        """Handed to the child's writer thread: the call returns before the trial is written."""
        self._call("log_trial", record, tuple(files))

    def flush(self) -> None:
        self._call("flush")

    def scenario_outcomes(self) -> list[Any]:
        return list(self._call("scenario_outcomes"))

    def finish_scenario(self, metrics: Any) -> None:
        self._call("finish_scenario", metrics)

    def fail_scenario(self) -> None:
        """As :meth:`Tracker.fail_scenario`; nothing when the recorder cannot be reached (the
        scenario run is then left RUNNING, and the next job marks it KILLED)."""
        try:
            self._call("fail_scenario")
        except Exception as err:  # the job's own error is the one raised
            log.debug("scenario run not marked failed: %s", err)

    def close(self) -> None:
        """The child's tracker of this job ends (its writer's records written)."""
        try:
            self._call("close")
        except Exception as err:  # the job's own error is the one raised
            log.debug("recorder: %s", err)


# -- the child process ---------------------------------------------------------------------------
def _emit(records: list[dict[str, Any]]) -> None:
    """The child's log records, through the job's loggers."""
    for fields in records:
        record = logging.makeLogRecord(fields)
        logger = logging.getLogger(record.name)
        if logger.isEnabledFor(record.levelno):
            logger.handle(record)


class _Collect(logging.Handler):
    """The child's log records, kept until the next answer carries them to the job."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[dict[str, Any]] = []
        self.guard = threading.Lock()

    def emit(self, record: logging.LogRecord) -> None:
        fields = dict(record.__dict__, msg=record.getMessage(), args=None, exc_info=None)
        fields["exc_text"] = None
        fields = {k: v for k, v in fields.items() if _plain(v)}
        with self.guard:
            self.records.append(fields)

    def take(self) -> list[dict[str, Any]]:
        with self.guard:
            records, self.records = self.records, []
        return records


def _plain(value: Any) -> bool:
    return value is None or isinstance(value, (str, int, float, bool))


def _portable(err: BaseException) -> BaseException:
    """``err`` as the job can raise it: itself where it pickles and its class imports without
    mlflow (vlmplan's own errors, Python's), else a :class:`RemoteError` that names it."""
    from vlmplan.store import RemoteError, from_store

    module = type(err).__module__
    if module == "builtins" or module.startswith("vlmplan."):
        try:
            if type(pickle.loads(pickle.dumps(err))) is type(err):
                return err
        except Exception:
            pass
    return RemoteError(type(err).__name__, str(err), store=from_store(err))


def _take(setting: dict[str, Any], plugin_names: Iterable[str]) -> None:
    """The job's folder, environment and plug-ins, in this process."""
    from vlmplan import plugins

    os.chdir(setting["cwd"])
    os.environ.clear()
    os.environ.update(setting["environ"])
    plugins.load(plugin_names)


def _prepare(setting: dict[str, Any], uri: str, experiment: str, wait_s: float,
             plugin_names: list[str]) -> None:  # fmt: skip
    """The job's store checked and opened and its experiment set up, while the job gets
    ready: its :class:`Tracker` then finds them done (``tracking.open_experiment``)."""
    from vlmplan.store import check_store
    from vlmplan.tracking import open_experiment
    from vlmplan.uris import register_uri_secrets

    _take(setting, plugin_names)
    register_uri_secrets(uri)
    check_store(uri, wait_s=wait_s)
    open_experiment(uri, experiment)


def _open(config: dict[str, Any], scenario: Scenario, described: dict[str, Any],
          setting: dict[str, Any]) -> Any:  # fmt: skip
    """The child's Tracker for one job, with the job's folder, environment and plug-ins."""
    from omegaconf import OmegaConf

    from vlmplan.tracking import Tracker

    cfg = OmegaConf.create(config)
    _take(setting, cfg.get("plugins") or ())
    return Tracker(cfg, scenario, described, pid=setting["pid"])


def _import_mlflow() -> None:
    """What this process is for, from its start: mlflow's client, its entities and its SQL
    store (a tracking server's jobs do not use the last; it is imported on this process's
    core, not the job's)."""
    import mlflow.entities  # noqa: F401
    import mlflow.tracking  # noqa: F401

    import vlmplan.tracking  # noqa: F401

    with contextlib.suppress(ImportError):
        import mlflow.store.tracking.sqlalchemy_store  # noqa: F401


def _tracker_call(trackers: dict[int, Any], failed: dict[int, BaseException], closed: set[int],
                  args: tuple[Any, ...], posted: bool) -> Any:  # fmt: skip
    """A job's call of its child tracker: its answer, or the error it raised (kept for the
    job's next call that waits, if nobody waits for this one)."""
    key, name, call_args = args
    if key in failed:
        closed.add(key)
        raise failed[key]
    try:
        attribute = getattr(trackers[key], name)
        value = attribute(*call_args) if callable(attribute) else attribute
    except BaseException as err:
        if posted:  # the job's next call that waits raises it
            failed[key] = _portable(err)
        raise
    if name in ("finish_scenario", "fail_scenario", "close"):
        closed.add(key)
    return value


def serve(inbox: IO[bytes], outbox: IO[bytes]) -> None:
    """Answer the job's calls until its end of the pipe closes."""
    trackers: dict[int, Any] = {}
    failed: dict[int, BaseException] = {}  # a job whose tracker could not be made: why
    closed: set[int] = set()  # trackers whose job has ended: let go at the next job's open
    unprepared: BaseException | None = None  # why the next job's store could not be set up
    collect = _Collect()
    root = logging.getLogger()
    root.handlers[:] = [collect]
    root.setLevel(logging.INFO)
    _import_mlflow()

    while True:
        message = _receive(inbox)
        if message is None:
            os._exit(0)  # the job's process ended: nothing more is written for it
        sequence, method, args, posted = message  # posted: nobody reads this answer
        value: Any = None
        try:
            if method == "prepare":
                unprepared = None  # this job's, not an earlier job's that never opened
                try:
                    _prepare(*args)
                except BaseException as err:
                    unprepared = _portable(err)
                    raise
            elif method == "open":
                for key in closed:
                    trackers.pop(key, None)
                    failed.pop(key, None)
                closed.clear()
                key = args[0]
                try:
                    if unprepared is not None:  # what its Tracker would meet again, after
                        raise unprepared  # as long a wait for the store
                    trackers[key] = _open(*args[1:])
                except BaseException as err:
                    failed[key] = _portable(err)
                    raise
                finally:
                    unprepared = None
            else:
                value = _tracker_call(trackers, failed, closed, args, posted)
            ok = True
        except BaseException as err:
            value, ok = _portable(err), False
        if isinstance(value, set):
            value = sorted(value)
        _send(outbox, (sequence, ok, value, collect.take()))


def main() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the job handles Ctrl-C, and tells this one
    outbox = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # a stray print cannot break the stream
    serve(sys.stdin.buffer, outbox)


if __name__ == "__main__":
    main()
