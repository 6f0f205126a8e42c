"""Model text is data: lone UTF-16 surrogates, NUL and invalid UTF-8 from a server crash nothing,
neither the job that received them nor a rerun that reads them back from the caches
(``vlmplan/text.py`` holds the policy). Every server here is a FakeServer on 127.0.0.1."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.fakeserver import FakeServer, completion
from tests.reliability.test_validity import vlmplan as run_vlmplan
from tests.test_tracking import by_kind, runs
from vlmplan.records import TrialRecord
from vlmplan.store import FIRST_ANSWER, REASON
from vlmplan.text import safe_text, text_bytes

HOSTILE = "\ud800 \udfff \x00"  # two lone surrogates (JSON "\ud800" decodes to one) and NUL
# A plan whose reasoning, an object name and the text after it hold them (not JSON-escaped:
# the characters themselves, which the server's JSON body escapes on the wire).
PLAN = (
    json.dumps(
        {
            "Reasoning": f"one box {HOSTILE} end",
            "Full Plan": [
                "pick(['red_box'], {})",
                "place(['red_box'], {'x': 0.0, 'y': 0.25, 'theta': 0.0})",
                f"pick(['bad{HOSTILE}'], {{}})",
            ],
        },
        ensure_ascii=False,
    )
    + f"\n{HOSTILE}"
)
NOT_A_PLAN = f"no plan here {HOSTILE} " * 20
INVALID_UTF8 = json.dumps(completion("x")).encode().replace(b'"x"', b'"\xff\xfe\xc3("')


def vlmplan(work: Path, *overrides: str) -> subprocess.CompletedProcess:
    return run_vlmplan(work, *overrides, "trials=1", timeout=900)


def llm(url: str, *more: str) -> list[str]:
    return [
        "model=litellm",
        "model.name=openai/test-model",
        f"model.api_base={url}/v1",
        "model.num_retries=1",
        "model.backoff_base_s=0.01",
        *more,
    ]


def clean(run: subprocess.CompletedProcess) -> None:
    """Exit 0, and no traceback, not even one the logging module printed and went on."""
    output = run.stdout + run.stderr
    assert run.returncode == 0, output[-3000:]
    assert "Traceback" not in output and "Logging error" not in output, output[-3000:]


def records(work: Path) -> dict[str, list[TrialRecord]]:
    """Planner id -> its trial records, oldest job first."""
    found: dict[str, list[TrialRecord]] = {}
    for path in sorted(work.glob("multirun/**/trial.json"), key=lambda p: p.stat().st_mtime):
        record = TrialRecord.from_dict(json.loads(path.read_text(encoding="utf-8")))
        found.setdefault(record.planner, []).append(record)
    return found


def test_text_bytes_and_safe_text_take_any_string():
    assert text_bytes("a\ud800b") == b"a\xed\xa0\x80b"  # its own bytes: distinct from U+FFFD
    assert text_bytes("a\ud800") != text_bytes("a\udfff") != text_bytes("a\ufffd")
    assert safe_text(f"x{HOSTILE}\t\n\x1b[31m") == "x\ufffd \ufffd \ufffd\t\n\ufffd[31m"
    safe_text(HOSTILE).encode("utf-8")  # encodable: no error


@pytest.mark.slow  # four jobs and the analysis: about 100 s on two cores
def test_surrogates_nul_and_invalid_utf8_from_a_server_crash_no_job_nor_rerun(tmp_path):
    """OL then CL (which reuses OL's first answer) against a server whose first body is
    invalid UTF-8 (a service failure, retried), then the plan with surrogates and NUL, then
    text that is not a plan; then both again with the server gone (every answer from the
    first-answer store and the response cache); then the summary and the report."""

    def respond(body, n):
        if n == 0:
            return 200, INVALID_UTF8
        return 200, completion(PLAN if n == 1 else NOT_A_PLAN)

    sweep = ["-m", "planner=ol,cl_short"]  # the model sends images; tracking and storyboard on
    with FakeServer(respond) as server:
        clean(vlmplan(tmp_path, *sweep, *llm(server.url)))
        asked = len(server.requests)
    assert asked == 3  # the invalid body and its retry, then CL's second query
    clean(vlmplan(tmp_path, *sweep, *llm(server.url), "rerun=true"))  # the server is gone

    by_planner = records(tmp_path)
    ol, cl = by_planner["ol"], by_planner["cl_short"]
    assert len(ol) == len(cl) == 2 and all(r.valid for r in ol + cl)
    for record in ol + cl:
        assert record.queries[0].response == PLAN  # kept exactly as received, both ways
    # the first answer is shared: whichever job asked first (the default launcher runs OL and
    # CL side by side), the other planner's first query reused it
    assert any(r.queries[0].reused_from is not None for r in (ol[0], cl[0]))
    assert cl[0].queries[1].response == cl[1].queries[1].response == NOT_A_PLAN
    assert all(q.cache_hit for r in (ol[1], cl[1]) for q in r.queries)  # nothing asked
    assert any("unknown object" in a.feedback and "\ud800" in a.feedback for a in ol[0].actions)
    boards = list(tmp_path.glob("multirun/**/storyboard.png"))
    assert len(boards) == 4

    trials = by_kind(runs(f"sqlite:///{tmp_path / 'mlflow.db'}")[1], "trial")
    want = hashlib.sha256(text_bytes(PLAN)).hexdigest()[:16]
    assert len(trials) == 4 and {r.data.tags[FIRST_ANSWER] for r in trials} == {want}

    summary = tmp_path / "summary.csv"
    for command in (
        ["summary", "--out", str(summary)],
        ["report", "--summary", str(summary), "--out", str(tmp_path / "report")],
    ):
        run = subprocess.run(
            [sys.executable, "-m", "analysis", *command],
            cwd=tmp_path, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        clean(run)
    assert (tmp_path / "report" / "index.html").exists()


def test_a_server_error_quoting_surrogates_is_a_service_failure(tmp_path):
    """An error body with surrogates and NUL: retried, logged, then an invalid trial whose
    reason is recorded (in MLflow with U+FFFD), the job going on (before: the log file
    handler failed, then MLflow refused the reason and the job stopped with exit 4)."""
    error = {"error": {"message": f"broken {HOSTILE} here"}}
    with FakeServer(lambda body, n: (500, error)) as server:
        run = vlmplan(tmp_path, *llm(server.url, "model.images=false", "planner=ol"))
    clean(run)
    (path,) = tmp_path.glob("multirun/**/trial.json")
    record = TrialRecord.from_dict(json.loads(path.read_text(encoding="utf-8")))
    assert not record.valid and record.invalid_cause == "service"
    assert "\ud800" in record.invalid_reason  # the record keeps the text as received
    (trial,) = by_kind(runs(f"sqlite:///{tmp_path / 'mlflow.db'}")[1], "trial")
    assert "broken \ufffd \ufffd \ufffd here" in trial.data.tags[REASON]
    logs = "".join(p.read_text(encoding="utf-8") for p in tmp_path.glob("multirun/**/*.log"))
    assert "retry 1/1" in logs and "\ufffd" in logs
