"""A job for a litellm model imports litellm before its first request needs it
(``LiteLLMModel.warm_up``, reached through the response cache's wrapper too): a library call's
job on its own thread before it opens its store and builds its scene (mlflow imports in its
process then, and two imports on two threads contend for the interpreter lock); a job of
``python -m vlmplan``, whose records are written by the recorder process, on a thread of its
own while it makes its renderer and scene (``run.warm_up_behind``). An import that fails
still fails the trial with the error, as before."""

from __future__ import annotations

import threading

import pytest

import vlmplan.planning.loop as loop
from tests.fakeserver import FakeServer, completion
from vlmplan.models import llm
from vlmplan.run import run_scenario


@pytest.fixture
def events(monkeypatch):
    """What happened, in order: litellm imported (by which thread), a scene built, the store
    opened. The real litellm is returned."""
    real = llm.import_litellm()
    seen: list[tuple[str, str]] = []

    def import_litellm():
        seen.append(("import", threading.current_thread().name))
        if getattr(import_litellm, "fails", False):
            raise ImportError("no module named litellm (test)")
        return real

    def scene(task):
        seen.append(("scene", ""))
        return real_scene(task)

    def open_client(uri):
        seen.append(("store", ""))
        return real_open(uri)

    import vlmplan.tracking as tracking

    real_scene, real_open = loop.Scene, tracking.open_client
    monkeypatch.setattr(llm, "import_litellm", import_litellm)
    monkeypatch.setattr(loop, "Scene", scene)
    monkeypatch.setattr(tracking, "open_client", open_client)
    return seen, import_litellm


def _job(make_cfg, tmp_path, url: str, *overrides: str):
    cfg = make_cfg(
        "model=litellm", "model.name=openai/test", f"model.api_base={url}/v1", "planner=ol",
        "trials=1", "model.num_retries=0",
        f"tracking.uri=sqlite:///{tmp_path}/mlflow.db", *overrides,
    )  # fmt: skip
    return run_scenario(cfg, tmp_path / "out")


def _plan_server():
    return FakeServer(lambda body, n: (200, completion('{"Full Plan": []}')))


@pytest.mark.parametrize("cache", ["true", "false"])  # on: the model is the cache's wrapper
def test_litellm_is_imported_on_the_jobs_thread_before_the_store_and_the_scene(
    events, make_cfg, tmp_path, cache
):
    seen, _ = events
    with _plan_server() as server:
        result = _job(make_cfg, tmp_path, server.url, f"cache.enabled={cache}")
    names = [what for what, _ in seen]
    assert names.index("import") < names.index("store") < names.index("scene")
    assert {thread for what, thread in seen if what == "import"} == {"MainThread"}
    assert len(server.requests) == 1 and result.records[0].valid


def test_a_failing_litellm_import_fails_the_trial_with_the_error(events, make_cfg, tmp_path):
    seen, import_litellm = events
    import_litellm.fails = True
    with _plan_server() as server:
        result = _job(
            make_cfg, tmp_path, server.url, "tracking.enabled=false", "cache.enabled=false"
        )
    (record,) = result.records
    assert not record.valid
    assert "no module named litellm (test)" in record.invalid_reason
    assert server.requests == []
    # the warm-up failed quietly; the trial's own attempt reported it
    assert [what for what, _ in seen].count("import") == 2


class _Warming:
    def __init__(self, fails: bool = False) -> None:
        self.threads: list[str] = []
        self.fails = fails

    def warm_up(self) -> None:
        self.threads.append(threading.current_thread().name)
        if self.fails:
            raise OSError("weights not found (test)")


def test_a_warm_up_behind_runs_once_on_its_thread_and_the_job_waits_for_it():
    from vlmplan.run import warm_up, warm_up_behind

    model = _Warming()
    warm_up_behind(model)
    warm_up(model)  # waits for it, and does not warm up again
    assert model.threads == ["warm-up"]
    warm_up(model)  # none under way: on the caller's thread
    assert model.threads == ["warm-up", "MainThread"]
    failing = _Warming(fails=True)
    warm_up_behind(failing)
    with pytest.raises(OSError, match="weights not found"):  # raised on the job's thread
        warm_up(failing)


def test_the_command_imports_litellm_on_a_thread_while_the_job_gets_ready(tmp_path):
    """``python -m vlmplan model=litellm``: the import runs on the ``warm-up`` thread, started
    before the renderer's probe, and the job's request follows it."""
    import os
    import subprocess
    import sys
    import textwrap
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    script = tmp_path / "job.py"
    with _plan_server() as server:
        script.write_text(
            textwrap.dedent(
                f"""
                import os, runpy, sys, threading
                import vlmplan.models.llm as llm, vlmplan.render as render
                real_import, real_probe = llm.import_litellm, render.probe_renderer
                def note(line):  # one write a line: the two threads' lines never interleave
                    os.write(1, (line + "\\n").encode())
                def import_litellm():
                    note("IMPORT " + threading.current_thread().name)
                    return real_import()
                def probe(*args):
                    note("PROBE")
                    return real_probe(*args)
                llm.import_litellm, render.probe_renderer = import_litellm, probe
                sys.argv = ["vlmplan", "env=cube_easy", "planner=ol", "model=litellm",
                            "model.name=openai/test", "model.api_base={server.url}/v1",
                            "trials=1", "model.num_retries=0", "cache.dir={tmp_path}/cache",
                            "tracking.uri=sqlite:///{tmp_path}/mlflow.db"]
                runpy.run_module("vlmplan", run_name="__main__")
                """
            )
        )
        env = dict(os.environ, PYTHONPATH=str(root), OPENAI_API_KEY="sk-test")
        done = subprocess.run(
            [sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True
        )
        assert done.returncode == 0, done.stderr[-3000:]
        assert len(server.requests) == 1
    lines = done.stdout.splitlines()
    imports = [x for x in lines if x.startswith("IMPORT")]
    assert imports[0] == "IMPORT warm-up" and "PROBE" in lines  # then the trial's, at once
