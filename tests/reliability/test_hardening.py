"""Hostile users and flaky providers, against servers on 127.0.0.1 that the tests start: keys in
variables of any name, slow replies, rate limits, a dead tracking server, absurd usage, tricky
``.env`` files."""

from __future__ import annotations

import email.utils
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.fakeserver import FakeServer, Trickle, completion
from vlmplan.credentials import load_env_file, redact, register_secret
from vlmplan.models import build_model
from vlmplan.models.base import ModelServiceError, Query
from vlmplan.models.configs import LiteLLMConfig
from vlmplan.models.llm import import_litellm
from vlmplan.planning.prompts import messages

KEY = "vk-Zq8X2mLr4TnW7pYc9BvK3sDh6FgJ"  # a key in a variable whose name says nothing
PLAN = json.dumps({"Full Plan": ["pick(['red_box'], {})"]})


def _model(url, **extra):
    return build_model(
        LiteLLMConfig(**{"id": "local", "name": "openai/test-model", "api_base": url + "/v1",
                         "num_retries": 0, "timeout": 10, "backoff_base_s": 0.01, **extra}),
        cache_dir=None,
    )  # fmt: skip


def _ask(model):
    return model.complete(Query(messages("x", None), None))


# -- 1. keys ---------------------------------------------------------------------------------------
def pieces(key: str) -> list[str]:
    return [key[i : i + 8] for i in range(len(key) - 7)]


def test_a_key_in_any_variable_and_every_piece_of_it_is_written_nowhere(tmp_path):
    """The server echoes the key it was sent, whole and as providers mangle it: a prefix, the
    masked form, split across lines; in an error body first, then in the completion."""

    def respond(body, n, headers):
        sent = headers.get("Authorization", "").removeprefix("Bearer ")
        mangled = (
            f"whole {sent}; prefix {sent[:12]}; masked {sent[:6]}****{sent[-4:]}; "
            f"split {sent[:13]}\n{sent[13:]}"
        )
        if n == 0:
            return 500, {"error": {"message": f"internal error for {mangled}"}}
        return 200, completion(PLAN + "\n" + mangled)

    work = tmp_path
    with FakeServer(respond) as server:
        env = {**os.environ, "VLLM_KEY": KEY}
        run = subprocess.run(
            [sys.executable, "-m", "vlmplan", "model=litellm", "model.name=openai/test-model",
             f"model.api_base={server.url}/v1", "model.api_key_env=VLLM_KEY", "model.num_retries=1",
             "model.backoff_base_s=0.01", "planner=ol", "trials=1", f"cache.dir={work / 'cache'}",
             f"hydra.run.dir={work / 'run'}"],
            cwd=work, capture_output=True, text=True, timeout=300, env=env,
        )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    sent = [{k.lower(): v for k, v in r["headers"].items()} for r in server.requests]
    assert any(KEY in h.get("authorization", "") for h in sent)
    written = [p for p in work.rglob("*") if p.is_file()]
    assert any(p.name == "trial.json" for p in written)
    for where, blob in [(str(p), p.read_bytes()) for p in written] + [
        ("stdout", run.stdout.encode()),
        ("stderr", run.stderr.encode()),
    ]:
        flat = blob.replace(b"\n", b"").replace(b"\\n", b"")
        for piece in pieces(KEY):
            assert piece.encode() not in flat, (where, piece)


def test_redact_removes_each_fragment_of_a_registered_key():
    register_secret(KEY)
    text = f"a {KEY[:9]}, b {KEY[5:20]}, c {KEY[:5]}****{KEY[-4:]}, d {KEY[:10]}\n  {KEY[10:]}"
    clean = redact(text)
    assert all(p not in clean.replace("\n", "").replace(" ", "") for p in pieces(KEY))
    assert KEY[-4:] not in clean and clean.count("[redacted]") >= 5


# -- 2. deadlines -------------------------------------------------------------------------------
def test_a_reply_at_four_bytes_a_second_ends_at_the_timeout(tmp_path):
    import_litellm()  # its import (3 s) is not the request's time
    with FakeServer(lambda body, n: (200, Trickle(json.dumps(completion(PLAN)).encode()))) as s:
        start = time.monotonic()
        with pytest.raises(ModelServiceError, match="Timeout: no complete reply within 5.0 s"):
            _ask(_model(s.url, timeout=5))
        assert time.monotonic() - start < 7.0


def test_a_trial_ends_at_its_time_limit_whatever_the_retries(make_cfg, tmp_path):
    from vlmplan.run import run_scenario

    with FakeServer(lambda body, n: (503, {"error": {"message": "busy"}}, 1.0)) as server:
        cfg = make_cfg(
            "model=litellm", "model.name=openai/test-model", f"model.api_base={server.url}/v1",
            "model.images=false", "planner=ol", "trials=1", "model.num_retries=50",
            "model.backoff_base_s=0.5", "model.trial_timeout=3",
        )  # fmt: skip
        start = time.monotonic()
        record = run_scenario(cfg, tmp_path / "run").records[0]
    assert time.monotonic() - start < 12.0
    assert not record.valid and "time limit (model.trial_timeout)" in record.invalid_reason


# -- 3. rate limits ------------------------------------------------------------------------------
@pytest.mark.parametrize("form", ["seconds", "http-date"])
def test_retry_after_is_honoured(form):
    def respond(body, n):
        if n < 2:
            after = (
                "3" if form == "seconds" else email.utils.formatdate(time.time() + 3, usegmt=True)
            )
            return 429, {"error": {"message": "rate limited"}}, 0.0, {"Retry-After": after}
        return 200, completion(PLAN)

    stamps = []
    with FakeServer(lambda body, n: (stamps.append(time.monotonic()), respond(body, n))[1]) as s:
        reply = _ask(_model(s.url, num_retries=3))
    assert reply.text.startswith(PLAN) and len(stamps) == 3
    gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    assert all(g >= 2.0 if form == "http-date" else g >= 3.0 for g in gaps), gaps


def test_retries_stop_at_the_retry_budget():
    def respond(body, n):
        return 429, {"error": {"message": "slow down"}}, 0.0, {"Retry-After": "2"}

    with FakeServer(respond) as s:
        start = time.monotonic()
        with pytest.raises(ModelServiceError, match="gave up after 2 attempts"):
            _ask(_model(s.url, num_retries=10, retry_budget_s=3))
    assert 2.0 <= time.monotonic() - start < 5.0


# -- 5. a dead tracking server -------------------------------------------------------------------
def test_a_closed_port_as_tracking_uri_fails_fast_naming_it(tmp_path):
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]  # closed again when the block ends: nothing listens
    uri = f"http://127.0.0.1:{port}"
    start = time.monotonic()
    run = subprocess.run(
        [sys.executable, "-m", "vlmplan", f"tracking.uri={uri}", "trials=1",
         f"cache.dir={tmp_path / 'cache'}", f"hydra.run.dir={tmp_path / 'run'}"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert time.monotonic() - start < 30.0
    assert (
        run.returncode == 4 and f"the MLflow tracking server at {uri} does not answer" in run.stderr
    )
    assert "Traceback" not in run.stderr


# -- 6. usage and cost ---------------------------------------------------------------------------
def test_absurd_usage_is_unknown_and_a_local_server_is_not_priced():
    reply = completion(PLAN, prompt_tokens=-100_000_000, completion_tokens=50)
    with FakeServer(lambda body, n: (200, reply)) as s:
        answer = _ask(_model(s.url))
        priced = _ask(_model(s.url, price_per_mtok=[1.0, 2.0]))
    assert (answer.prompt_tokens, answer.completion_tokens, answer.cost_usd) == (0, 50, 0.0)
    assert any("prompt_tokens -100000000 refused" in n for n in answer.notes)
    assert priced.cost_usd == pytest.approx(50 * 2.0 / 1e6)


# -- 7. env_file ---------------------------------------------------------------------------------
def test_an_env_file_sets_keys_only(tmp_path, monkeypatch):
    for name in ("T_API_KEY", "T_TOKEN", "T_QUOTED_KEY", "T_PLAIN", "PYTHONPATH_X", "T_SECRET"):
        monkeypatch.delenv(name, raising=False)
    path = tmp_path / ".env"
    path.write_text(
        "# keys\n"
        "export T_API_KEY=sk-abcdefgh12345  # a comment after the value\n"
        "T_TOKEN='tok en with spaces'\n"
        'T_QUOTED_KEY="a#b"\n'
        "LD_PRELOAD=/tmp/evil.so\n"
        "PYTHONPATH=/tmp/evil\n"
        "MLFLOW_TRACKING_URI=http://127.0.0.1:1\n"
        "PATH=/tmp/evil\n"
        "T_PLAIN=not-a-key\n",
        encoding="utf-8",
    )
    before = {
        n: os.environ.get(n) for n in ("LD_PRELOAD", "PYTHONPATH", "MLFLOW_TRACKING_URI", "PATH")
    }
    loaded, ignored = load_env_file(path)
    assert sorted(loaded) == ["T_API_KEY", "T_QUOTED_KEY", "T_TOKEN"]
    assert (
        os.environ["T_API_KEY"] == "sk-abcdefgh12345"
        and os.environ["T_TOKEN"] == "tok en with spaces"
    )
    assert os.environ["T_QUOTED_KEY"] == "a#b"
    assert sorted(ignored) == ["LD_PRELOAD", "MLFLOW_TRACKING_URI", "PATH", "PYTHONPATH", "T_PLAIN"]
    assert {n: os.environ.get(n) for n in before} == before
    assert "sk-abcdefgh12345" not in redact("echo sk-abcdefgh12345")
    for name in loaded:
        monkeypatch.delenv(name)


def test_main_says_which_env_file_names_were_ignored(tmp_path):
    (tmp_path / "k.env").write_text("LD_PRELOAD=/tmp/x.so\nSOME_API_KEY=sk-0123456789abc\n")
    run = subprocess.run(
        [sys.executable, "-m", "vlmplan", "trials=1", f"env_file={tmp_path / 'k.env'}",
         "tracking.enabled=false", f"cache.dir={tmp_path / 'cache'}",
         f"hydra.run.dir={tmp_path / 'run'}"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
        env={k: v for k, v in os.environ.items() if k != "SOME_API_KEY"},
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert "env_file: ignored LD_PRELOAD" in run.stderr and "set SOME_API_KEY" in run.stderr
    assert not any(Path(p).name == "x.so" for p in os.environ.get("LD_PRELOAD", "").split(":"))
