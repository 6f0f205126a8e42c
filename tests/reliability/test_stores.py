"""The tracking store, found and waited for as the user meant: paths that mean themselves, one
lock per store however it is spelled, locks any user of the machine may take, a server that
hangs or asks for a password, and records that no clock step can reorder (#25, items 4-10)."""

from __future__ import annotations

import base64
import os
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from analysis import summary as summary_mod
from tests.conftest import compose_config
from vlmplan import locks, uris
from vlmplan.run import ResumeError, run_scenario
from vlmplan.scenario import scenario_of

ROOT = Path(__file__).resolve().parents[2]


# -- 4. a working folder whose name a URI would read otherwise ---------------------------------
@pytest.mark.parametrize("folder", ["q?x=1", "pct%41x", "exp%20a", "hash#1 and space"])
def test_the_default_store_is_in_the_folder_whatever_its_name(folder, tmp_path, monkeypatch):
    work = tmp_path / folder
    work.mkdir()
    (tmp_path / "exp a").mkdir()  # the sibling a decoded %20 would land in
    monkeypatch.chdir(work)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    uri = uris.resolve_uri()
    assert uris.sqlite_path(uri) == work / "mlflow.db"
    cfg = compose_config(
        ["env=cube_easy", "model=oracle", "planner=ol", "trials=1", f"cache.dir={tmp_path / 'c'}"]
    )
    result = run_scenario(cfg, tmp_path / "out")
    assert result.metrics.n_valid == 1
    assert (work / "mlflow.db").is_file() and (work / "mlflow.db.lock").is_file()
    assert sorted(p.name for p in (tmp_path / "exp a").iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([folder, "exp a", "c", "out"])
    artifacts = list((work / "mlruns").rglob("trial.json"))  # beside the database
    assert len(artifacts) == 1
    from analysis.guide import guide

    shown = guide(None, "vlmplan", tmp_path / "reports", "http://127.0.0.1:5000")
    assert "storyboard.png" in shown.splitlines()[-1]  # found under the quoted artifact URI
    table = summary_mod.from_mlflow(uri)
    assert table["n_valid"].tolist() == [1]


# -- 10. one store, one lock, however it is spelled --------------------------------------------
def test_one_store_spelled_two_ways_is_one_lock(tmp_path, monkeypatch):
    same = [
        ("http://127.0.0.1:5000", "http://localhost:5000/"),
        ("http://LOCALHOST:5000/mlflow/", "http://127.0.0.1:5000/mlflow"),
        ("https://user:pw@Example.org/", "https://other@example.org:443"),
        ("http://bob:x@127.0.0.1:5000", "http://localhost:5000/"),
        (uris.sqlite_uri(tmp_path / "m.db"), f"sqlite:///{tmp_path}/./sub/../m.db"),
        ("postgresql://me:secret@DB.example:5432/mlflow", "postgresql://db.example/mlflow/"),
        ("postgresql+psycopg2://me@localhost/m", "postgresql://127.0.0.1:5432/m"),
        ("mysql+pymysql://u:p@Host/m", "mysql://host:3306/m"),
        ("postgresql+psycopg2:///m?host=/run/pg", "postgresql:///m/?host=/run/pg"),
    ]
    for a, b in same:
        assert locks.lock_path(a, "vlmplan", "k") == locks.lock_path(b, "vlmplan", "k"), (a, b)
    monkeypatch.chdir(tmp_path)
    assert uris.identity("sqlite:///m.db") == uris.identity(uris.sqlite_uri(tmp_path / "m.db"))
    assert locks.lock_path("http://127.0.0.1:5000", "vlmplan", "k") != locks.lock_path(
        "http://127.0.0.1:5001", "vlmplan", "k"
    )


# -- 8. a second user of the machine -------------------------------------------------------------
def _as_user(uid: int, fn) -> int:
    """Run ``fn`` in a forked child as user ``uid``; its exit status (0 when it returned)."""
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        code = 1
        try:
            os.setgid(uid)
            os.setuid(uid)
            fn()
            code = 0
        except PermissionError:
            code = 3
        except BaseException:
            code = 4
        finally:
            os._exit(code)
    return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to act as a second user")
def test_a_second_user_locks_in_the_shared_folder_and_no_lock_file_stays(tmp_path, monkeypatch):
    base = Path(os.environ.get("TMPDIR", "/tmp")) / f"vlmplan-lock-test-{os.getpid()}"
    base.mkdir(mode=0o755)
    try:
        monkeypatch.setenv("VLMPLAN_LOCK_DIR", str(base / "locks"))
        old_umask = os.umask(0o022)  # a user's usual umask: files 644, folders 755 by default
        try:
            with locks.scenario_lock("http://localhost:5000", "e", "k1", "first"):
                folder = base / "locks"
                assert oct(folder.stat().st_mode & 0o7777) == oct(locks.SHARED_DIR_MODE)
                (held,) = folder.iterdir()
                assert oct(held.stat().st_mode & 0o777) == oct(locks.LOCK_FILE_MODE)
                # the other user cannot take the lock root holds: it waits (killed after 1.5 s)
                child = os.fork()
                if child == 0:  # pragma: no cover - the child
                    os.setgid(65534)
                    os.setuid(65534)
                    with locks.scenario_lock("http://127.0.0.1:5000/", "e", "k1", "second"):
                        os._exit(9)  # must not get here while the parent holds it
                time.sleep(1.5)
                done, _ = os.waitpid(child, os.WNOHANG)
                assert done == 0, "the second user took a lock that is held"
                os.kill(child, 9)
                os.waitpid(child, 0)
            # another scenario, and the same one once it is free: both fine for the other user
            status = _as_user(65534, lambda: _lock_twice(["k1", "k2"]))
            assert status == 0
            # a lock file another user made read-only (as older versions did) still locks
            stale = locks.lock_path("http://localhost:5000", "e", "k3")
            stale.write_text("")
            os.chmod(stale, 0o644)
            assert _as_user(65534, lambda: _lock_twice(["k3"])) == 0
            stale.unlink()
        finally:
            os.umask(old_umask)
        assert list((base / "locks").iterdir()) == []  # none left per scenario
    finally:
        subprocess.run(["rm", "-rf", str(base)], check=False)


def _lock_twice(keys: list[str]) -> None:
    for key in keys:
        with locks.scenario_lock("http://localhost:5000", "e", key, key):
            pass


def test_a_waiter_on_a_lock_whose_file_its_holder_removed_takes_the_new_file(tmp_path):
    path = tmp_path / "x.lock"
    order: list[str] = []
    inside = threading.Event()

    def second() -> None:
        inside.wait()
        with locks.file_lock(path, remove=True):
            order.append("second in")
            time.sleep(0.5)
            order.append("second out")

    def third() -> None:  # arrives after the first holder removed the file the second waited on
        inside.wait()
        time.sleep(0.45)
        with locks.file_lock(path, remove=True):
            order.append("third in")
            order.append("third out")

    threads = [threading.Thread(target=second), threading.Thread(target=third)]
    for t in threads:
        t.start()
    with locks.file_lock(path, remove=True):
        inside.set()
        time.sleep(0.3)
    for t in threads:
        t.join(10)
    # never two holders at once: each "in" is followed by its own "out"
    assert [o.split()[1] for o in order] == ["in", "out", "in", "out"], order
    assert not path.exists()


_HOLD = """
import sys, time
from vlmplan import locks
with locks.scenario_lock("http://localhost:5000", "e", sys.argv[1], "held"):
    print("held", flush=True)
    time.sleep(60)
"""


def test_the_lock_file_of_a_killed_holder_goes_with_the_next_lock_taken(tmp_path, monkeypatch):
    """A holder killed (SIGKILL) cannot remove its file; the next scenario lock of any
    scenario deletes it, having locked it first, and leaves a live holder's file alone."""
    monkeypatch.setenv("VLMPLAN_LOCK_DIR", str(tmp_path / "locks"))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    holders = {
        key: subprocess.Popen(
            [sys.executable, "-c", _HOLD, key], stdout=subprocess.PIPE, text=True, env=env
        )
        for key in ("killed", "alive")
    }
    try:
        for holder in holders.values():
            assert holder.stdout.readline().strip() == "held"
        holders["killed"].kill()
        holders["killed"].wait(10)
        left = locks.lock_path("http://localhost:5000", "e", "killed")
        alive = locks.lock_path("http://localhost:5000", "e", "alive")
        assert left.exists() and alive.exists()
        with locks.scenario_lock("http://localhost:5000", "e", "next", "next"):
            assert not left.exists()
            assert alive.exists() and "process" in alive.read_text()
        assert sorted(p.name for p in (tmp_path / "locks").iterdir()) == [alive.name]
        assert holders["alive"].poll() is None  # still holding it, undisturbed
    finally:
        for holder in holders.values():
            holder.kill()
            holder.wait(10)
    with locks.scenario_lock("http://localhost:5000", "e", "last", "last"):
        pass
    assert list((tmp_path / "locks").iterdir()) == []  # none left per scenario


# -- 6. a server that answers /health and hangs on the rest; 7. credentials ---------------------
class _Store:
    """/health answers (given the right basic credentials, where ``password`` is set); every
    other request hangs until ``hang_s`` passes, or answers 503 at once (``hang_s`` 0)."""

    def __init__(self, hang_s: float, password: str | None = None) -> None:
        self.seen_auth: list[tuple[str, str | None]] = []
        store = self
        expected = (
            "Basic " + base64.b64encode(f"alice:{password}".encode()).decode() if password else None
        )

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def _answer(self) -> None:
                auth = self.headers.get("Authorization")
                store.seen_auth.append((self.path, auth))
                if self.path.startswith("/health"):
                    ok = expected is None or auth == expected
                    self.send_response(200 if ok else 401)
                    self.send_header("Content-Length", "2")
                    self.end_headers()
                    self.wfile.write(b"OK")
                    return
                if hang_s:
                    time.sleep(hang_s)
                    return
                self.send_response(503)
                self.send_header("Content-Length", "0")
                self.end_headers()

            do_GET = do_POST = _answer

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]

    def __enter__(self) -> _Store:
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self.server.server_close()


def _job(
    tmp_path: Path, uri: str, *extra: str, mlflow_uri: str | None = None
) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
    if mlflow_uri:
        env["MLFLOW_TRACKING_URI"] = mlflow_uri
    return subprocess.run(
        [sys.executable, "-m", "vlmplan", f"tracking.uri={uri}", "trials=1", "planner=ol",
         f"cache.dir={tmp_path / 'cache'}", f"hydra.run.dir={tmp_path / 'run'}", *extra],
        cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip


def test_a_server_that_hangs_past_its_health_check_stops_the_job_within_the_wait(tmp_path):
    with _Store(hang_s=60) as store:
        uri = f"http://127.0.0.1:{store.port}"
        start = time.monotonic()
        run = _job(tmp_path, uri, "tracking.wait_s=8")
        took = time.monotonic() - start
    assert run.returncode == 4, run.stderr[-3000:]
    assert took < 40, took  # the wait (8 s) and start-up, not 12 x 3 x 60 s
    assert f"the MLflow store at {uri} failed or did not answer within tracking.wait_s=8" in (
        run.stderr
    )
    assert "Traceback" not in run.stderr


@pytest.mark.parametrize("given", ["override", "environment"])
def test_a_tracking_uri_with_credentials_is_accepted_and_the_password_shown_nowhere(
    given, tmp_path
):
    password = "pw-Zq81xLmN"
    with _Store(hang_s=0, password=password) as store:
        uri = f"http://alice:{password}@127.0.0.1:{store.port}"
        if given == "override":
            run = _job(tmp_path, uri, "tracking.wait_s=4")
        else:
            run = _job(tmp_path, "null", "tracking.wait_s=4", mlflow_uri=uri)
    assert run.returncode == 4, run.stderr[-3000:]
    assert "does not answer" not in run.stderr  # the health check passed with the credentials
    health = [auth for path, auth in store.seen_auth if path.startswith("/health")]
    api = [auth for path, auth in store.seen_auth if path.startswith("/api")]
    expected = "Basic " + base64.b64encode(f"alice:{password}".encode()).decode()
    assert health == [expected] and api and set(api) == {expected}  # MLflow sent them too
    # named without its password: moved out of the command line, or hidden
    shown = f"http://127.0.0.1:{store.port}" if given == "override" else "***@127.0.0.1"
    assert shown in run.stderr.split("the MLflow store at ")[1].split()[0]
    assert password not in run.stderr + run.stdout
    for path in (tmp_path / "run").rglob("*"):
        if path.is_file():
            assert password not in path.read_text(errors="replace"), path


def _analysis(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
    return subprocess.run(
        [sys.executable, "-m", "analysis", *args], cwd=tmp_path, capture_output=True,
        text=True, timeout=120, env=env,
    )  # fmt: skip


def test_the_analysis_says_a_store_failed_in_its_budget_without_the_password(tmp_path):
    """The readers wait as the job does: a server that does not answer, or fails every call
    after its health check, is exit 4 naming the store with its password hidden, within
    ``--wait-s`` (MLflow's own message, and its traceback, spell the URI as given)."""
    password = "pw-Zq81xLmN"
    with _Store(hang_s=0) as gone:
        port = gone.port  # a port nothing listens on once the server is closed
    dead = f"http://alice:{password}@127.0.0.1:{port}"
    run = _analysis(tmp_path, "summary", "--tracking-uri", dead, "--out", "s.csv")
    assert run.returncode == 4, run.stderr[-3000:]
    assert "does not answer" in run.stderr and f"alice:***@127.0.0.1:{port}" in run.stderr
    with _Store(hang_s=0, password=password) as store:  # /health answers, the rest is 503
        uri = f"http://alice:{password}@127.0.0.1:{store.port}"
        start = time.monotonic()
        runs = [
            _analysis(
                tmp_path, "summary", "--tracking-uri", uri, "--out", "s.csv", "--wait-s", "4"
            ),
            _analysis(tmp_path, "guide", "--tracking-uri", uri, "--wait-s", "4"),
        ]
        took = time.monotonic() - start
    assert any(path.startswith("/api") for path, _ in store.seen_auth)
    assert took < 60, took
    for failed in [run, *runs]:
        assert failed.returncode == 4, failed.stderr[-3000:]
        assert failed.stderr.startswith("error: the MLflow ")  # store, or tracking server
        assert "at http://alice:***@127.0.0.1:" in failed.stderr
        assert password not in failed.stderr + failed.stdout
        assert "Traceback" not in failed.stderr
    assert not (tmp_path / "s.csv").exists()


def test_a_sqlite_path_that_is_no_mlflow_store_is_said_so_and_left_as_it_is(tmp_path):
    """Junk, a folder, an empty file, another program's database: the analysis says what the
    path is, exit 4, and writes nothing into it (before: MLflow retried a folder for 1 min 44 s,
    then a traceback; it made its tables in an empty file or another program's database); a
    job refuses the first two as fast."""
    import sqlite3

    (tmp_path / "junk.db").write_text("junk")
    (tmp_path / "folder.db").mkdir()
    (tmp_path / "empty.db").write_bytes(b"")
    with sqlite3.connect(tmp_path / "other.db") as db:
        db.execute("create table t (a)")
    before = {p.name: p.read_bytes() for p in tmp_path.glob("*.db") if p.is_file()}
    said = {
        "junk": "it is not an SQLite database",
        "folder": "it is a folder",
        "empty": "holds no MLflow tables",
        "other": "holds no MLflow tables",
    }
    for name, what in said.items():
        uri = f"sqlite:///{tmp_path / name}.db"
        run = _analysis(tmp_path, "summary", "--tracking-uri", uri, "--out", "s.csv")
        assert run.returncode == 4 and what in run.stderr, (name, run.stderr[-2000:])
        assert "Traceback" not in run.stderr
    assert {p.name: p.read_bytes() for p in tmp_path.glob("*.db") if p.is_file()} == before
    job = _job(tmp_path, f"sqlite:///{tmp_path / 'junk.db'}")
    assert job.returncode == 4 and "it is not an SQLite database" in job.stderr, job.stderr[-2000:]
    job = _job(tmp_path, f"sqlite:///{tmp_path / 'other.db'}")  # MLflow would add its tables
    assert job.returncode == 4 and "another program's database (tables t)" in job.stderr
    assert (tmp_path / "other.db").read_bytes() == before["other.db"]


def test_a_store_locked_by_a_writer_is_not_taken_for_another_programs(tmp_path):
    """While a writer holds the database, what tables it has cannot be told: the reader goes
    on to MLflow's own calls, which wait for it (before: "holds no MLflow tables")."""
    import sqlite3

    from vlmplan.store import sqlite_tables

    path = tmp_path / "m.db"
    with sqlite3.connect(path) as db:
        db.execute("create table experiments (a)")
    writer = sqlite3.connect(path, isolation_level=None)
    writer.execute("begin exclusive")
    try:
        assert sqlite_tables(path, timeout_s=0.2) is None
    finally:
        writer.execute("rollback")
        writer.close()
    assert sqlite_tables(path) == {"experiments"}


def test_the_health_check_waits_no_longer_than_the_budget():
    """A server that takes the connection and never answers: the health check gives up within
    a short budget (before: always 5 s)."""
    import socket

    from vlmplan.store import TrackingError, check_store

    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        start = time.monotonic()
        with pytest.raises(TrackingError, match="does not answer"):
            check_store(f"http://127.0.0.1:{silent.getsockname()[1]}", wait_s=0.5)
        assert time.monotonic() - start < 4.0


def test_a_report_beside_a_store_that_fails_is_the_summarys_alone(tmp_path):
    """The report needs the store only for the parts drawn from it: a store that does not
    answer leaves those out, said on the page, and the rest is written (before: exit 4)."""
    summary = ROOT / "tests" / "analysis" / "data" / "summary_small.csv"
    with _Store(hang_s=0) as gone:
        port = gone.port
    uri = f"http://alice:pw-Zq81xLmN@127.0.0.1:{port}"
    run = _analysis(tmp_path, "report", "--summary", str(summary), "--out", "rep",
                    "--tracking-uri", uri, "--wait-s", "4")  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    page = (tmp_path / "rep" / "index.html").read_text()
    assert "the parts read from it" in page and "alice:***@127.0.0.1" in page
    assert "pw-Zq81xLmN" not in page + run.stderr + run.stdout
    assert (tmp_path / "rep" / "observations.md").exists()
    from mlflow.tracking import MlflowClient

    store = f"sqlite:///{tmp_path / 'mlflow.db'}"
    MlflowClient(tracking_uri=store).create_experiment("other")
    run = _analysis(tmp_path, "report", "--summary", str(summary), "--out", "rep2",
                    "--tracking-uri", store, "--experiment", "nope")  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert "no experiment &#x27;nope&#x27;" in (tmp_path / "rep2" / "index.html").read_text()


def test_redaction_hides_every_password_in_text(monkeypatch):
    for name in ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD", "MLFLOW_TRACKING_URI"):
        monkeypatch.delenv(name, raising=False)  # take_credentials sets them: undone after
    text = "at http://u:p%40ss@h:5000/x and postgresql://me:secret@db/m?password=two&x=1"
    out = uris.redact(text)
    assert "p%40ss" not in out and "secret" not in out and "two" not in out
    assert "http://u:***@h:5000/x" in out and "x=1" in out
    assert uris.credentials("http://u:p%40ss@h:5000/x") == ("http://h:5000/x", "u", "p@ss")
    argv = uris.take_credentials(["env=cube_easy", "tracking.uri=http://u:p%40ss@h:5000"])
    assert argv == ["env=cube_easy", "tracking.uri=http://h:5000"]
    assert os.environ["MLFLOW_TRACKING_USERNAME"] == "u"
    assert os.environ["MLFLOW_TRACKING_PASSWORD"] == "p@ss"
    monkeypatch.delenv("MLFLOW_TRACKING_USERNAME")
    monkeypatch.delenv("MLFLOW_TRACKING_PASSWORD")
    quoted = uris.take_credentials(["tracking.uri='http://u:p@h1:5000',http://v:q@h2"])
    assert quoted == ["tracking.uri='http://h1:5000',http://h2"]  # Hydra's quotes, a sweep's list
    database = "tracking.uri=postgresql://me:secret@db/m"  # MLflow takes no separate password
    assert uris.take_credentials([database]) == [database]
    assert uris.redact("http://u:p@ss@h/x") == "http://u:***@h/x"  # an unquoted @ in it
    cfg = compose_config(
        [
            "model=litellm",
            "model.name=openai/x",
            "model.api_base=http://bob:hunter22@10.0.0.5:8000/v1",
        ]
    )
    bare = compose_config(
        ["model=litellm", "model.name=openai/x", "model.api_base=http://10.0.0.5:8000/v1"]
    )
    assert "hunter22" not in scenario_of(cfg).label
    assert scenario_of(cfg).key == scenario_of(bare).key


# -- 9. a resume across prompt or code versions -------------------------------------------------
def test_an_edited_prompt_is_another_scenario(make_cfg, tmp_path, monkeypatch):
    from vlmplan.tasks.spec import TaskSpec

    cfg = make_cfg("env=cube_easy", "model=oracle", "planner=ol", "trials=1")
    before = scenario_of(cfg)
    run_scenario(cfg, tmp_path / "a")
    original = TaskSpec.description
    monkeypatch.setattr(TaskSpec, "description", lambda self: original(self) + "Be careful.\n")
    after = scenario_of(cfg)
    assert (after.key, after.pair_key) != (before.key, before.pair_key)
    again = run_scenario(
        make_cfg("env=cube_easy", "model=oracle", "planner=ol", "trials=2"), tmp_path / "b"
    )
    assert [r.trial for r in again.records] == [0, 1]  # nothing resumed from the old prompt
    table = summary_mod.from_mlflow(cfg.tracking.uri)
    assert sorted(table["n_valid"].tolist()) == [1, 2]  # two rows, never one of mixed prompts


def test_every_prompt_file_is_in_the_key(monkeypatch):
    """Each planner template the package ships enters every task's prompts digest, and each
    other prompt file is a task's description (which ``test_an_edited_prompt_is_another_scenario``
    edits): a template file added to ``vlmplan/prompts`` without joining the digest fails here."""
    from importlib.resources import files

    from vlmplan import scenario
    from vlmplan.tasks import get_task, task_ids

    shipped = {p.name for p in Path(str(files("vlmplan") / "prompts")).glob("*.txt")}
    planners = {f"{name}.txt" for name in scenario.PLANNER_TEMPLATES}
    assert planners <= shipped
    assert shipped - planners == {Path(get_task(t).prompt_path()).name for t in task_ids()}
    before = {t: scenario.prompts_digest(t) for t in task_ids()}
    original = Path.read_text
    for name in sorted(planners):
        with monkeypatch.context() as patched:

            def edited(self, *args, _name=name, **kwargs):
                text = original(self, *args, **kwargs)
                return text + " " if self.name == _name else text

            patched.setattr(Path, "read_text", edited)
            changed = {t for t in task_ids() if scenario.prompts_digest(t) != before[t]}
        assert changed == set(task_ids()), name


def test_a_resume_by_other_code_warns_names_it_and_strict_refuses(
    make_cfg, tmp_path, monkeypatch, caplog
):
    import vlmplan.tracking as tracking

    base = ("env=cube_easy", "model=oracle", "planner=ol")
    run_scenario(make_cfg(*base, "trials=1"), tmp_path / "a")
    monkeypatch.setattr(tracking, "code_version_label", lambda: "0.1.0+other")
    with pytest.raises(ResumeError, match=r"0\.1\.0\+other"):
        run_scenario(make_cfg(*base, "trials=2", "resume.strict=true"), tmp_path / "b")
    caplog.clear()
    resumed = run_scenario(make_cfg(*base, "trials=2"), tmp_path / "c")
    assert [r.trial for r in resumed.records] == [1]
    assert "recorded by code version(s)" in caplog.text
    table = summary_mod.from_mlflow(make_cfg(*base).tracking.uri)
    (versions,) = table["code_versions"].tolist()
    assert "0.1.0+other" in versions.split() and len(versions.split()) == 2


def test_strict_resume_refusal_is_exit_2(tmp_path):
    base = [sys.executable, "-m", "vlmplan", "trials=1", "planner=ol",
            f"tracking.uri={uris.sqlite_uri(tmp_path / 'm.db')}", f"cache.dir={tmp_path / 'c'}"]  # fmt: skip
    first = subprocess.run([*base, f"hydra.run.dir={tmp_path / 'r1'}"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=300)  # fmt: skip
    assert first.returncode == 0, first.stderr[-2000:]
    import sqlite3

    with sqlite3.connect(tmp_path / "m.db") as db:  # as if another code version recorded it
        db.execute("UPDATE tags SET value = '0.0.9+old' WHERE key = 'vlmplan.code_version'")
    second = subprocess.run([*base, "trials=2", "resume.strict=true", f"hydra.run.dir={tmp_path / 'r2'}"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert second.returncode == 2, second.stderr[-2000:]
    assert "0.0.9+old" in second.stderr and "resume.strict=true refuses" in second.stderr
