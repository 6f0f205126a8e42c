"""The recorder process (``tracking.recorder``, vlmplan/recorder.py): a job's MLflow records
written by a child process that imports mlflow on the other core. The records are the ones the
job's own Tracker makes (with the job's process named in them), the job's process never imports
mlflow, the child's errors and log lines reach the job, and a child that dies stops the job
with a TrackingError instead of a hang."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from vlmplan import recorder
from vlmplan.store import RemoteError, TrackingError, from_store

ROOT = Path(__file__).resolve().parents[2]
SKIPPED_TAGS = {"vlmplan.pid", "vlmplan.parent_run", "mlflow.parentRunId"}  # ids and the pid


def _runs(uri: str, experiment: str) -> dict[str, dict]:
    """Each run of the experiment by its name: tags (less ids and the pid), params, metrics
    (less times), artifact names."""
    from mlflow.tracking import MlflowClient

    from vlmplan.store import search_all_runs

    client = MlflowClient(uri)
    found = client.get_experiment_by_name(experiment)
    assert found is not None
    runs = {}
    for run in search_all_runs(client, found.experiment_id, ""):
        tags = {k: v for k, v in run.data.tags.items() if k not in SKIPPED_TAGS}
        artifacts = sorted(a.path for a in client.list_artifacts(run.info.run_id))
        runs[run.info.run_name] = {
            "status": run.info.status,
            "tags": tags,
            "params": run.data.params,
            "metrics": run.data.metrics,
            "artifacts": artifacts,
            "pid": run.data.tags.get("vlmplan.pid"),
        }
    return runs


@pytest.fixture
def unasked(monkeypatch):
    """What each job's ``RemoteTracker.begin_unasked`` answered, in order."""
    answers: list[bool] = []
    original = recorder.RemoteTracker.begin_unasked

    def spy(self, rerun):
        answers.append(original(self, rerun))
        return answers[-1]

    monkeypatch.setattr(recorder.RemoteTracker, "begin_unasked", spy)
    return answers


@pytest.fixture
def command_process(monkeypatch):
    """This process as a command's (``recorder.start``), put back after the test with no
    recorder left for the tests that follow."""
    monkeypatch.setattr(recorder, "_command", False)
    yield
    recorder.let_go()


def test_records_through_the_recorder_are_the_jobs_own(make_cfg, tmp_path, unasked):
    """The first job finds no store and starts its trials before the recorder is ready
    (``begin_unasked``); the second finds its trials recorded and runs none."""
    from vlmplan.run import run_scenario

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    for mode, experiment in (("process", "process"), ("inline", "inline"), ("process", "process")):
        cfg = make_cfg(
            "model=oracle", "planner=cl_short", "trials=2", f"tracking.recorder={mode}",
            f"tracking.experiment={experiment}", f"cache.dir={tmp_path / mode}-cache",
        )  # fmt: skip
        result = run_scenario(cfg, tmp_path / f"{mode}-{len(unasked)}")
        assert result.scenario_run_id
        assert len(result.records) == (0 if len(unasked) == 2 else 2)
    assert unasked == [True, False]  # the second process job: the key is recorded, it asks
    assert not recorder.started()  # library calls: not the command's process
    inline, remote = _runs(uri, "inline"), _runs(uri, "process")
    assert sorted(inline) == sorted(remote) and len(remote) == 3  # the scenario, two trials
    scenario = "cube_easy/oracle/CL-S"
    attempts = [
        r["tags"].pop("vlmplan.attempt", None) for r in (remote[scenario], inline[scenario])
    ]
    assert attempts == ["2", "1"]  # the second process job resumed the scenario run
    for name, run in remote.items():
        assert run["pid"] == str(os.getpid())  # the job's process, not the recorder's
        for part in ("status", "tags", "params", "artifacts"):
            assert run[part] == inline[name][part], (name, part)
        assert set(run["metrics"]) == set(inline[name]["metrics"])


def test_a_job_of_the_command_never_imports_mlflow_itself(tmp_path):
    """``auto``: a job of ``python -m vlmplan`` records through the recorder, and its own
    process never imports mlflow (what it cost the job: 3 to 5 s; SQLAlchemy's URL parser,
    0.2 s, reads a SQLite URI for the locks)."""
    script = tmp_path / "job.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import atexit, json, sys
            sys.argv = ["vlmplan", "env=cube_easy", "model=oracle", "planner=ol", "trials=1",
                        "tracking.uri=sqlite:///{tmp_path / "mlflow.db"}",
                        "cache.dir={tmp_path / "cache"}", "hydra.run.dir={tmp_path / "out"}"]
            def report():
                names = [m for m in sys.modules if m.split(".")[0] == "mlflow"]
                print("IMPORTED " + json.dumps(names))
            atexit.register(report)
            import runpy
            runpy.run_module("vlmplan", run_name="__main__")  # python -m vlmplan
            """
        )
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    done = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-3000:]
    (line,) = [x for x in done.stdout.splitlines() if x.startswith("IMPORTED ")]
    assert json.loads(line.removeprefix("IMPORTED ")) == []
    assert "scenario run" in done.stdout  # recorded, in the store
    runs = _runs(f"sqlite:///{tmp_path / 'mlflow.db'}", "vlmplan")
    assert sorted(r["status"] for r in runs.values()) == ["FINISHED", "FINISHED"]


def test_inline_and_a_budget_record_in_the_jobs_process(make_cfg):
    assert recorder.wanted(make_cfg("tracking.recorder=process"), started_here=False)
    assert recorder.wanted(make_cfg(), started_here=True)  # auto, in the command's process
    assert not recorder.wanted(make_cfg(), started_here=False)  # auto, a library call
    assert not recorder.wanted(make_cfg("tracking.recorder=inline"), started_here=True)
    assert not recorder.wanted(make_cfg("tracking.recorder=process", "budget.usd=1"), True)
    assert not recorder.wanted(make_cfg("tracking.enabled=false"), started_here=True)


def test_a_store_failure_in_the_recorder_stops_the_job_as_inline(make_cfg, tmp_path):
    """A store that is a folder: the same TrackingError either way."""
    from vlmplan.run import run_scenario

    (tmp_path / "folder.db").mkdir()
    messages = {}
    for mode in ("inline", "process"):
        cfg = make_cfg(
            "model=oracle", "planner=ol", "trials=1", f"tracking.recorder={mode}",
            f"tracking.uri=sqlite:///{tmp_path / 'folder.db'}",
        )  # fmt: skip
        with pytest.raises(TrackingError) as caught:
            run_scenario(cfg, tmp_path / mode)
        messages[mode] = str(caught.value)
    assert messages["process"] == messages["inline"]


def test_an_error_the_job_cannot_import_comes_as_a_remote_error_that_says_whence():
    import sqlalchemy.exc

    err = recorder._portable(sqlalchemy.exc.OperationalError("SELECT", {}, Exception("locked")))
    assert isinstance(err, RemoteError) and err.type_name == "OperationalError"
    assert from_store(err) and "locked" in str(err)
    assert not from_store(recorder._portable(ValueError("x")))  # Python's: itself
    assert type(recorder._portable(ValueError("x"))) is ValueError
    assert type(recorder._portable(TrackingError("gone"))) is TrackingError


def test_the_childs_log_records_reach_the_jobs_loggers(caplog):
    collect = recorder._Collect()
    child = logging.getLogger("vlmplan.tracking.child-test")
    child.addHandler(collect)
    try:
        child.warning("store busy, retrying in %d s", 3)
    finally:
        child.removeHandler(collect)
    caplog.clear()  # the line as the child logged it: what follows is the job's
    with caplog.at_level(logging.INFO):
        recorder._emit(collect.take())
    assert [(r.name, r.levelname, r.getMessage()) for r in caplog.records] == [
        ("vlmplan.tracking.child-test", "WARNING", "store busy, retrying in 3 s")
    ]
    assert collect.take() == []


def test_a_recorder_that_dies_stops_the_job_with_a_tracking_error():
    child = recorder.Recorder()
    try:
        child.process.kill()
        child.process.wait(timeout=30)
        with pytest.raises(TrackingError, match="recorder process"):
            child.call("tracker", 0, "flush", ())
        with pytest.raises(TrackingError, match="cannot be used"):
            child.call("tracker", 0, "flush", ())
    finally:
        child.close()


def test_an_answer_to_an_interrupted_call_is_skipped():
    """A call interrupted (Ctrl-C) after its message went leaves its answer in the pipe: the
    next call reads past it to its own."""
    child = recorder.Recorder()
    try:
        child.sequence += 1  # as if call number 1 was sent and its answer never read
        recorder._send(child.process.stdin, (child.sequence, "tracker", (1, "flush", ()), False))
        with pytest.raises(KeyError, match="^2$"):  # call 2's own answer: no tracker 2 in the child
            child.call("tracker", 2, "flush", ())
    finally:
        child.close()


def test_the_store_is_unrecorded_only_where_certain(tmp_path):
    """``store.scenario_unrecorded``: a file not there yet, or MLflow's tables without the
    key; anything else (another key's runs aside) makes the job ask the store."""
    import sqlite3

    from mlflow.tracking import MlflowClient

    from vlmplan.store import SCENARIO, scenario_unrecorded

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    assert scenario_unrecorded(uri, "k1")
    client = MlflowClient(uri)
    run = client.create_run(client.create_experiment("e"), tags={SCENARIO: "k1"})
    assert not scenario_unrecorded(uri, "k1")
    assert scenario_unrecorded(uri, "k2")
    client.delete_run(run.info.run_id)  # a deleted run still holds its key: not certain
    assert not scenario_unrecorded(uri, "k1")
    (tmp_path / "folder.db").mkdir()
    assert not scenario_unrecorded(f"sqlite:///{tmp_path / 'folder.db'}", "k1")
    with sqlite3.connect(tmp_path / "other.db") as db:
        db.execute("create table notes (x)")
    assert not scenario_unrecorded(f"sqlite:///{tmp_path / 'other.db'}", "k1")
    (tmp_path / "dangling.db").symlink_to(tmp_path / "nowhere" / "x.db")
    assert not scenario_unrecorded(f"sqlite:///{tmp_path / 'dangling.db'}", "k1")
    assert not scenario_unrecorded("http://127.0.0.1:9", "k1")
    assert not scenario_unrecorded(str(tmp_path / "mlruns"), "k1")  # a folder store


def test_a_model_whose_queries_are_paid_for_waits_for_the_store(make_cfg, tmp_path, unasked,
                                                                monkeypatch):  # fmt: skip
    from vlmplan.models.oracle import OracleModel
    from vlmplan.run import run_scenario

    monkeypatch.setattr(OracleModel, "queries_free", False)
    cfg = make_cfg("model=oracle", "planner=ol", "trials=1", "tracking.recorder=process")
    assert len(run_scenario(cfg, tmp_path / "out").records) == 1
    assert unasked == []  # never asked: the store was


def test_the_command_starts_the_recorder_before_composing_unless_nothing_is_recorded(
    monkeypatch,
):
    started = []
    monkeypatch.setattr(recorder, "recorder", lambda: started.append(1))
    for argv, wanted in [
        (["env=cube_easy", "model=oracle"], True),
        (["budget.usd=null", "tracking.enabled=true"], True),
        (["-m", "planner=ol,cl_short"], False),  # a sweep's jobs start their own
        (["hydra.mode=MULTIRUN", "planner=ol,cl_short"], False),
        (["--cfg", "job"], False),
        (["tracking.enabled=false"], False),
        (["tracking.enabled=False"], False),
        (["tracking.recorder=inline"], False),
        (["budget.usd=2"], False),
        (["+estimate.out=est.json"], False),
        (["estimate.enabled=true"], False),
        (["estimate=true"], False),  # as typed: the command's early start reads argv unchanged
    ]:
        started.clear()
        recorder.early(argv)
        assert bool(started) == wanted, argv


def test_a_recorder_started_early_is_let_go_where_the_config_records_nothing(
    make_cfg, command_process
):
    recorder.early(["model=oracle"])
    child = recorder._recorder
    assert child is not None and not recorder.started()
    recorder.start(make_cfg("tracking.enabled=false"))
    assert recorder._recorder is None and recorder.started()
    assert child.process.poll() is not None  # it ended


def test_a_store_the_recorder_could_not_prepare_fails_the_job_as_inline(
    make_cfg, tmp_path, command_process
):
    """``prepare`` has the recorder check and open the store ahead of the job: a store that
    cannot be opened (a folder) stops the job with the message the job's own Tracker gives."""
    from vlmplan.run import run_scenario

    (tmp_path / "folder.db").mkdir()
    messages = {}
    for mode in ("inline", "auto"):
        cfg = make_cfg(
            "model=oracle", "planner=ol", "trials=1", f"tracking.recorder={mode}",
            f"tracking.uri=sqlite:///{tmp_path / 'folder.db'}",
        )  # fmt: skip
        recorder.start(cfg)
        recorder.prepare(cfg)  # the command's, once the config and model are checked
        assert (recorder._recorder is not None) == (mode == "auto")
        with pytest.raises(TrackingError) as caught:
            run_scenario(cfg, tmp_path / mode)
        messages[mode] = str(caught.value)
    assert messages["auto"] == messages["inline"]


def test_python_m_vlmplan_starts_its_recorder_before_importing_hydra(tmp_path):
    """The recorder's mlflow import (2 to 3 s) overlaps all of the job's own start-up."""
    script = tmp_path / "job.py"
    script.write_text(
        textwrap.dedent(
            """
            import runpy, sys
            import vlmplan.recorder as recorder
            spawn = recorder.recorder
            def noted():
                print("HYDRA_AT_SPAWN", "hydra" in sys.modules, flush=True)
                return spawn()
            recorder.recorder = noted
            sys.argv = ["vlmplan", "env=cube_easy", "trials=0"]  # refused after the spawn
            runpy.run_module("vlmplan", run_name="__main__")
            """
        )
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    done = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert done.returncode == 2, done.stderr[-2000:]  # trials=0: a bad configuration
    assert "HYDRA_AT_SPAWN False" in done.stdout.splitlines()[0]
    assert not (tmp_path / "mlflow.db").exists()  # refused: no store made


def test_a_call_interrupted_while_it_waits_leaves_the_recorder_usable(tmp_path):
    """Ctrl-C while a call waits for its answer (the first waits out the child's mlflow
    import): the job's later calls (marking the scenario run FAILED) still reach the child,
    the interrupted call's answer dropped when it comes."""
    script = tmp_path / "interrupt.py"
    script.write_text(
        textwrap.dedent(
            """
            import os, signal, threading
            from vlmplan import recorder
            child = recorder.Recorder()
            threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT)).start()
            try:
                child.call("tracker", 1, "flush", ())
                print("NOT INTERRUPTED")
            except KeyboardInterrupt:
                print("INTERRUPTED")
            try:
                child.call("tracker", 2, "flush", ())
            except KeyError as err:
                print("ANSWERED", err)
            except Exception as err:
                print("BROKEN", type(err).__name__, err)
            child.close()
            """
        )
    )
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=300,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )  # fmt: skip
    assert done.stdout.splitlines()[:2] == ["INTERRUPTED", "ANSWERED 2"], done.stdout + done.stderr


def test_answers_to_posted_calls_never_fill_the_pipe():
    """Posted calls are not waited for, but the child answers each (with its log lines): those
    answers are read as they come, or a child with a full pipe would stop reading, and the
    job would wait on it for ever."""
    import threading

    child = recorder.Recorder()
    try:
        big = "x" * 20_000  # each answer is a KeyError naming it: 20 KB
        posting = threading.Thread(
            target=lambda: [child.post("tracker", big + str(i), "flush", ()) for i in range(40)],
            daemon=True,
        )
        posting.start()
        posting.join(timeout=240)
        assert not posting.is_alive(), "the recorder stopped reading: its answers filled the pipe"
        with pytest.raises(KeyError):
            child.call("tracker", 0, "flush", ())
    finally:
        child.process.kill()
        child.close()


def test_a_recorder_never_sent_anything_ends_at_once():
    """Let go before any call (a config that records nothing, a refused one): the child is
    ended, not waited for while it still imports mlflow."""
    import signal

    child = recorder.Recorder()
    child.close()
    assert child.process.returncode == -signal.SIGKILL


def test_the_child_runs_this_vlmplan_whatever_folder_the_command_is_started_in(
    tmp_path, monkeypatch
):
    """``python -m`` would put the current folder first: started in another checkout, the
    child would run that checkout's recorder (and Tracker)."""
    other = tmp_path / "vlmplan"
    other.mkdir()
    (other / "__init__.py").write_text("")
    (other / "recorder.py").write_text("import sys\nsys.exit(3)\n")
    monkeypatch.chdir(tmp_path)
    child = recorder.Recorder()
    try:
        with pytest.raises(KeyError):  # this vlmplan's child: no tracker 1
            child.call("tracker", 1, "flush", ())
    finally:
        child.close()


def test_a_forked_process_starts_a_recorder_of_its_own(monkeypatch, command_process):
    """A launcher's worker forked from a process with a recorder (joblib's multiprocessing
    backend) must not share its pipes: it starts its own, and leaves the parent's alone."""
    parent = recorder.recorder()
    pid = os.getpid()
    with monkeypatch.context() as forked_here:
        forked_here.setattr(os, "getpid", lambda: pid + 1)
        forked = recorder.recorder()
        parent.close()  # as the forked process's exit would: not the parent's to end
        parent_alive = parent.process.poll() is None
    assert forked is not parent and parent_alive
    forked.owner = pid  # this process's after all: ended here
    forked.close()
    parent.close()
    assert parent.process.poll() is not None and forked.process.poll() is not None


def test_a_store_an_earlier_job_could_not_prepare_is_not_the_next_jobs(
    make_cfg, tmp_path, command_process
):
    """A reused worker: a job whose store could not be prepared and which never opened its
    tracker (it stopped before) leaves nothing for the next job, whose own store is sound."""
    from vlmplan.run import run_scenario

    (tmp_path / "folder.db").mkdir()
    bad = make_cfg("model=oracle", "planner=ol", "trials=1",
                   f"tracking.uri=sqlite:///{tmp_path / 'folder.db'}")  # fmt: skip
    recorder.start(bad)
    recorder.prepare(bad)  # fails in the child; this job stops before its tracker
    good = make_cfg("model=oracle", "planner=ol", "trials=1",
                    f"tracking.uri=sqlite:///{tmp_path / 'mlflow.db'}")  # fmt: skip
    recorder.start(good)
    recorder.prepare(good)
    assert len(run_scenario(good, tmp_path / "out").records) == 1
