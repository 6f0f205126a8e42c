"""A job for a litellm model imports litellm on a background thread from the moment the model
is ready, before it builds its scene, so that the first request waits only for what is left of
the import; an import that fails still fails the trial with the error, as before."""

from __future__ import annotations

import threading

import pytest

import vlmplan.planning.loop as loop
from tests.fakeserver import FakeServer, completion
from vlmplan.models import llm
from vlmplan.run import run_scenario


@pytest.fixture
def events(monkeypatch):
    """What happened, in order: ``start_import`` called, litellm imported (by which thread),
    a scene built. The background import has not run yet in this process; the real litellm is
    returned."""
    real = llm.import_litellm()
    seen: list[tuple[str, str]] = []
    monkeypatch.setattr(llm, "_preloads", [])

    def start_import() -> None:
        seen.append(("start_import", ""))
        original_start()

    def import_litellm():
        seen.append(("import", threading.current_thread().name))
        if getattr(import_litellm, "fails", False):
            raise ImportError("no module named litellm (test)")
        return real

    def scene(task):
        seen.append(("scene", ""))
        return real_scene(task)

    original_start, real_scene = llm.start_import, loop.Scene
    monkeypatch.setattr(llm, "start_import", start_import)
    monkeypatch.setattr(llm, "import_litellm", import_litellm)
    monkeypatch.setattr(loop, "Scene", scene)
    yield seen, import_litellm
    for thread in llm._preloads:
        thread.join(timeout=30)


def _job(make_cfg, tmp_path, url: str):
    cfg = make_cfg(
        "model=litellm", "model.name=openai/test", f"model.api_base={url}/v1", "planner=ol",
        "trials=1", "tracking.enabled=false", "cache.enabled=false", "model.num_retries=0",
    )  # fmt: skip
    return run_scenario(cfg, tmp_path / "out")


def _plan_server():
    return FakeServer(lambda body, n: (200, completion('{"Full Plan": []}')))


def test_litellm_import_starts_on_its_thread_before_the_scene_is_built(events, make_cfg, tmp_path):
    seen, _ = events
    with _plan_server() as server:
        result = _job(make_cfg, tmp_path, server.url)
    for thread in llm._preloads:
        thread.join(timeout=30)
    names = [what for what, _ in seen]
    assert names.index("start_import") < names.index("scene")
    assert ("import", "import-litellm") in seen  # the background thread imported it
    assert len(server.requests) == 1 and result.records[0].valid


def test_a_failing_litellm_import_fails_the_trial_with_the_error(events, make_cfg, tmp_path):
    seen, import_litellm = events
    import_litellm.fails = True
    with _plan_server() as server:
        result = _job(make_cfg, tmp_path, server.url)
    (record,) = result.records
    assert not record.valid
    assert "no module named litellm (test)" in record.invalid_reason
    assert server.requests == []
    # the background attempt failed quietly; the trial's own attempt reported it
    threads = {thread for what, thread in seen if what == "import"}
    assert "import-litellm" in threads and len(threads) == 2
