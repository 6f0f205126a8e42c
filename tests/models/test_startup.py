"""A job for a litellm model imports litellm on its own thread before it opens its store and
builds its scene (``LiteLLMModel.warm_up``; not on a thread of its own, whose file reads would
contend with the job's for the interpreter lock); an import that fails still fails the trial
with the error, as before."""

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
        "trials=1", "cache.enabled=false", "model.num_retries=0",
        f"tracking.uri=sqlite:///{tmp_path}/mlflow.db", *overrides,
    )  # fmt: skip
    return run_scenario(cfg, tmp_path / "out")


def _plan_server():
    return FakeServer(lambda body, n: (200, completion('{"Full Plan": []}')))


def test_litellm_is_imported_on_the_jobs_thread_before_the_store_and_the_scene(
    events, make_cfg, tmp_path
):
    seen, _ = events
    with _plan_server() as server:
        result = _job(make_cfg, tmp_path, server.url)
    names = [what for what, _ in seen]
    assert names.index("import") < names.index("store") < names.index("scene")
    assert {thread for what, thread in seen if what == "import"} == {"MainThread"}
    assert len(server.requests) == 1 and result.records[0].valid


def test_a_failing_litellm_import_fails_the_trial_with_the_error(events, make_cfg, tmp_path):
    seen, import_litellm = events
    import_litellm.fails = True
    with _plan_server() as server:
        result = _job(make_cfg, tmp_path, server.url, "tracking.enabled=false")
    (record,) = result.records
    assert not record.valid
    assert "no module named litellm (test)" in record.invalid_reason
    assert server.requests == []
    # the warm-up failed quietly; the trial's own attempt reported it
    assert [what for what, _ in seen].count("import") == 2
