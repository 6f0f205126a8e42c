"""The litellm path against a local OpenAI-compatible server that the test starts."""

from __future__ import annotations

import base64
import json
import time

import pytest

from tests.conftest import compose_config
from tests.fakeserver import FakeServer, Truncated, completion, local_model
from vlmplan.models import build_model
from vlmplan.models.base import ModelConfigError, ModelFatalError, ModelServiceError, Query
from vlmplan.models.configs import OracleConfig
from vlmplan.planners.study import ClosedLoop, OpenLoop
from vlmplan.planning.loop import TrialRunner, TrialSettings
from vlmplan.planning.prompts import messages
from vlmplan.render import Views
from vlmplan.tasks import get_task

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("preset", "key", "path"),
    [
        ("gpt-4.1-mini", "OPENAI_API_KEY", "/v1/chat/completions"),
        ("llama-4-maverick", "DEEPINFRA_API_KEY", "/v1/chat/completions"),
        ("gemini-2.5-flash", "GEMINI_API_KEY", "/v1/models/gemini-2.5-flash:generateContent"),
    ],
)
def test_provider_presets_send_both_images_at_temperature_zero(preset, key, path, monkeypatch):
    monkeypatch.setenv(key, "sk-test-not-real")
    cfg = compose_config([f"model={preset}", "model.num_retries=0"])
    with FakeServer(lambda body, n: (503, {"error": {"message": "intercepted"}})) as server:
        cfg.model.api_base = server.url + "/v1"
        model = build_model(cfg.model, cache_dir=None)
        model.check_ready()
        with pytest.raises(ModelServiceError):
            model.complete(
                Query(messages("plan please", Views(PNG + b"front", PNG + b"top")), None)
            )
        request = server.requests[0]
    assert request["path"] == path
    body = request["body"]
    if preset.startswith("gemini"):
        parts = body["contents"][0]["parts"]
        images = [p["inline_data"] for p in parts if "inline_data" in p]
        assert [i["mime_type"] for i in images] == ["image/png", "image/png"]
        assert [base64.b64decode(i["data"]) for i in images] == [PNG + b"front", PNG + b"top"]
        assert body["generationConfig"]["temperature"] == 0
        # its thinking counts against the output limit: a fixed budget leaves room for a plan
        generation = body["generationConfig"]
        assert generation["thinkingConfig"]["thinkingBudget"] == 4096
        limit = generation.get("maxOutputTokens", generation.get("max_output_tokens"))
        assert limit - 4096 >= 4096
    else:
        content = body["messages"][0]["content"]
        urls = [c["image_url"]["url"] for c in content if c["type"] == "image_url"]
        assert [base64.b64decode(u.split(",", 1)[1]) for u in urls] == [
            PNG + b"front",
            PNG + b"top",
        ]
        assert all(u.startswith("data:image/png;base64,") for u in urls)
        # unresized, as the study sends them: "auto" (the default) may downscale the views
        assert [c["image_url"].get("detail") for c in content if c["type"] == "image_url"] == [
            "high",
            "high",
        ]
        assert body["temperature"] == 0


def test_the_gemini_preset_can_leave_thinking_to_the_provider(monkeypatch):
    """``model.thinking_budget=null`` sends no thinking setting (the service's own default,
    dynamic for Gemini 2.5 Flash), and is another model: its label and key say so."""
    from vlmplan.scenario import scenario_of

    monkeypatch.setenv("GEMINI_API_KEY", "sk-test-not-real")
    bodies = {}
    for budget in ("4096", "null"):
        cfg = compose_config(
            ["model=gemini-2.5-flash", "model.num_retries=0", f"model.thinking_budget={budget}"]
        )
        with FakeServer(lambda body, n: (503, {"error": {"message": "intercepted"}})) as server:
            cfg.model.api_base = server.url + "/v1"
            model = build_model(cfg.model, cache_dir=None)
            model.check_ready()
            with pytest.raises(ModelServiceError):
                model.complete(Query(messages("plan please", None), None))
            scenario = scenario_of(cfg)
            bodies[budget] = (server.requests[0]["body"], scenario.model_label, scenario.key)
    assert bodies["4096"][0]["generationConfig"]["thinkingConfig"]["thinkingBudget"] == 4096
    assert "thinkingConfig" not in bodies["null"][0]["generationConfig"]
    assert bodies["null"][1] != bodies["4096"][1]
    assert bodies["null"][2] != bodies["4096"][2]


def test_missing_key_is_an_error_naming_the_variable(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    cfg = compose_config(["model=gpt-4.1-mini"])
    model = build_model(cfg.model, cache_dir=None)
    with pytest.raises(ModelConfigError, match="OPENAI_API_KEY"):
        model.check_ready()


@pytest.fixture(scope="module")
def canned_plan():
    """A feasible plan for cube_easy's condition 0, as a model would answer (from the oracle)."""
    task = get_task("cube_easy")
    oracle = build_model(OracleConfig(id="oracle"), None)
    runner = TrialRunner(task, oracle, OpenLoop())
    record, _ = runner.run(0)
    assert record.metrics.task_completed
    return record.queries[0].response


def test_canned_response_flows_through_parsing_execution_and_metrics(canned_plan, tmp_path):
    task = get_task("cube_easy")
    with FakeServer(lambda body, n: (200, completion(canned_plan, 1234, 321))) as server:
        model = local_model(server.url, tmp_path / "cache")
        ol = OpenLoop()
        runner = TrialRunner(task, model, ol, TrialSettings(width=160, height=120))
        record, images = runner.run(0)
        assert len(server.requests) == 1
        body = server.requests[0]["body"]
        assert body["temperature"] == 0
        urls = [
            c["image_url"]["url"]
            for c in body["messages"][0]["content"]
            if c["type"] == "image_url"
        ]
        assert len(urls) == 2 and all(
            base64.b64decode(u.split(",", 1)[1]).startswith(PNG) for u in urls
        )
        assert record.valid and record.metrics.task_completed and record.actions_executed == 14
        assert (record.prompt_tokens, record.completion_tokens, record.cache_hits) == (1234, 321, 0)
        assert set(images) == {"q00_front.png", "q00_top.png"}

        # The same request again: answered from the cache, nothing sent.
        again, _ = TrialRunner(task, model, ol, TrialSettings(width=160, height=120)).run(0)
        assert len(server.requests) == 1 and again.cache_hits == 1
        assert again.queries[0].response == record.queries[0].response

        # A closed-loop planner's first plan is open loop's very response (a cache hit).
        cl = ClosedLoop(id="cl_full", horizon="full", warm_start=True)
        cl_record, _ = TrialRunner(task, model, cl, TrialSettings(width=160, height=120)).run(0)
        assert (
            cl_record.queries[0].cache_hit and cl_record.queries[0].plan == record.queries[0].plan
        )
        runner.close()


def test_retries_absorb_rate_limits(tmp_path):
    def respond(body, n):
        return (
            (429, {"error": {"message": "slow down"}})
            if n < 2
            else (200, completion('{"Full Plan": []}'))
        )

    with FakeServer(respond) as server:
        reply = local_model(server.url, tmp_path).complete(Query(messages("x", None), None))
    assert len(server.requests) == 3 and reply.text == '{"Full Plan": []}'


def test_retries_run_out_into_a_service_error(tmp_path):
    with (
        FakeServer(lambda body, n: (500, {"error": {"message": "boom"}})) as server,
        pytest.raises(ModelServiceError, match="gave up after 3 attempts"),
    ):
        local_model(server.url, tmp_path).complete(Query(messages("x", None), None))
    assert len(server.requests) == 3


def test_a_request_never_waits_past_the_timeout(tmp_path):
    with FakeServer(lambda body, n: (200, completion("late"), 5.0)) as server:
        model = local_model(server.url, tmp_path, timeout=0.5, num_retries=1)
        start = time.perf_counter()
        with pytest.raises(ModelServiceError):
            model.complete(Query(messages("x", None), None))
        assert time.perf_counter() - start < 4.0


FAULTS = {
    "429": ((429, {"error": {"message": "slow down"}}), "RateLimitError"),
    "500": ((500, {"error": {"message": "boom"}}), "InternalServerError"),
    "503": ((503, {"error": {"message": "overloaded"}}), "ServiceUnavailableError"),
    "hang": ((200, completion("late"), 3.0), "Timeout"),
    "non-JSON": ((200, b"<html>502 Bad Gateway</html>"), "Expecting value"),
    "truncated": ((200, Truncated(json.dumps(completion("cut")).encode())), "Connection error"),
    "no choices": ((200, {"id": "x", "object": "chat.completion", "choices": []}), "malformed"),
}


@pytest.mark.parametrize("fault", FAULTS)
def test_each_fault_is_retried_then_named(fault, tmp_path):
    response, name = FAULTS[fault]
    with FakeServer(lambda body, n: response if n == 0 else (200, completion("fine"))) as server:
        model = local_model(server.url, tmp_path / "a", timeout=1.0, num_retries=1)
        assert model.complete(Query(messages("x", None), None)).text == "fine"  # absorbed
    with FakeServer(lambda body, n: response) as server:
        model = local_model(server.url, tmp_path / "b", timeout=1.0, num_retries=1)
        with pytest.raises(ModelServiceError, match="gave up after 2 attempts") as err:
            model.complete(Query(messages("x", None), None))
    assert name in str(err.value) and len(server.requests) == 2


def test_refusals_and_client_errors_are_not_retried(tmp_path):
    null = completion("x")
    null["choices"][0]["message"]["content"] = None
    with FakeServer(lambda body, n: (200, null)) as server:
        assert (
            local_model(server.url, tmp_path).complete(Query(messages("x", None), None)).text == ""
        )
    with (
        FakeServer(lambda body, n: (401, {"error": {"message": "bad key"}})) as server,
        pytest.raises(ModelFatalError, match="the key was refused.*AuthenticationError"),
    ):
        local_model(server.url, tmp_path).complete(Query(messages("x", None), None))
    assert len(server.requests) == 1


def test_requests_reuse_their_threads(tmp_path):
    """One thread per request would give the allocator a new arena each time: the process
    would grow over a long sweep (test_long_run)."""
    import threading

    def request_threads():
        return sum(t.name == "model-request" for t in threading.enumerate())

    with FakeServer(lambda body, n: (200, completion("fine"))) as server:
        model = local_model(server.url, tmp_path)
        model.complete(Query(messages("warm up", None), None))
        before = request_threads()
        for i in range(20):
            model.complete(Query(messages(f"x{i}", None), None))
    assert request_threads() == before


def test_litellm_refers_to_the_messages_instead_of_copying_their_images_for_its_log():
    """litellm builds a logging record per request; by default it copies the messages with
    each base64 image cut short, scanning every string under the interpreter lock (4 % of a
    sweep's held lock, profiled). No callback of ours reads the record: vlmplan sets
    MAX_BASE64_LENGTH_FOR_LOGGING=0 before the import, so the record holds the messages as
    they are (a user's own setting wins)."""
    from vlmplan.models.llm import import_litellm

    import_litellm()
    from litellm.litellm_core_utils.logging_utils import truncate_base64_in_messages

    image = {"type": "image_url", "image_url": {"url": "data:image/png;base64," + "A" * 10_000}}
    messages = [{"role": "user", "content": [{"type": "text", "text": "x"}, image]}]
    assert truncate_base64_in_messages(messages) is messages
