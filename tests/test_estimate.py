"""The estimate (issue #29 items 1 and 2): it sends nothing, counts a shared first answer once
over a sweep's jobs, is resume-aware, and after a pilot is within 15 % of what the rest costs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.fakeserver import FakeServer, completion
from vlmplan.estimate import LATENCY_ASSUMED_S, Figures, JobEstimate, makespan, total

PRICE = "model.price_per_mtok=[1000,2000]"  # USD per million tokens: a trial costs about 1 USD


def vlmplan(cwd: Path, *overrides: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "vlmplan", *overrides],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=900,
        env={**__import__("os").environ, "OPENAI_API_KEY": "sk-test"},
    )


def prompt_of(body: dict) -> str:
    content = body["messages"][-1]["content"]
    if isinstance(content, str):
        return content
    return "".join(part.get("text", "") for part in content if part.get("type") == "text")


def oracle_server(answers: dict[str, str], usage: dict[str, int] | None = None) -> FakeServer:
    """Answers each prompt with the oracle's plan for it, reporting usage by the texts' length
    (so the tokens vary from query to query as a provider's do), added up in ``usage``."""
    usage = usage if usage is not None else {}

    def respond(body, n):
        prompt = prompt_of(body)
        text = answers.get(prompt, '{"Reasoning": "", "Full Plan": []}')
        usage["prompt_tokens"] = usage.get("prompt_tokens", 0) + len(prompt) // 4
        return 200, completion(text, len(prompt) // 4, len(text) // 4)

    return FakeServer(respond, keep_requests=False)


def litellm_args(server: FakeServer, tmp_path: Path, *extra: str) -> list[str]:
    return [
        "model=litellm",
        "model.name=openai/x",
        f"model.api_base={server.url}/v1",
        "model.images=false",
        "model.max_tokens=2000",
        PRICE,
        f"tracking.uri=sqlite:///{tmp_path / 'mlflow.db'}",
        f"cache.dir={tmp_path / 'cache'}",
        *extra,
    ]


def figures(queries: float, usd: float, wall: float = 10.0, trials: int = 1) -> Figures:
    return Figures(trials, queries, 10 * queries, 5 * queries, usd, wall)


def test_a_first_answer_shared_by_two_jobs_is_counted_once_and_jobs_share_lanes():
    first = (figures(1, 0.5), figures(1, 1.0))
    ol = JobEstimate("ol", figures(1, 0.5), figures(1, 1.0), {"k": first})
    cl = JobEstimate("cl", figures(4, 2.0, 30.0), figures(14, 9.0, 60.0), {"k": first})
    expected, worst = total([ol, cl], lanes=1)
    assert expected.queries == 4 and expected.usd == pytest.approx(2.0)
    assert worst.queries == 14 and worst.usd == pytest.approx(9.0)
    assert expected.trials == 2 and expected.prompt_tokens == 40
    assert expected.wall_s == 40.0 and worst.wall_s == 70.0  # one after another
    assert total([ol, cl], lanes=2)[0].wall_s == 30.0  # side by side: the longer one
    assert makespan([5, 5, 5], 2) == 10 and makespan([], 3) == 0


@pytest.mark.slow
def test_estimate_of_a_sweep_sends_nothing_writes_nothing_and_counts_first_answers_once(tmp_path):
    with oracle_server({}) as server:
        out = tmp_path / "estimate.json"
        result = vlmplan(
            tmp_path,
            "-m",
            "env=cube_easy",
            "planner=ol,cl_short",
            "trials=3",
            *litellm_args(server, tmp_path),
            f"hydra.sweep.dir={tmp_path / 'multirun'}",
            "estimate=true",
            f"estimate.out={out}",
            "hydra/launcher=basic",
        )
        assert result.returncode == 0, result.stderr[-3000:]
        assert len(server.requests) == 0  # nothing sent
    assert not (tmp_path / "mlflow.db").exists()  # nor a store made
    data = json.loads(out.read_text())
    assert set(data) == {"total", "jobs"}
    labels = [j["label"] for j in data["jobs"]]
    assert [label.rsplit("/", 1)[1] for label in labels] == ["OL", "CL-S"]
    assert all(label.startswith("cube_easy/openai/x[") for label in labels)
    keys = {"trials", "queries", "prompt_tokens", "completion_tokens", "usd", "wall_s"}
    for part in (data["total"], *data["jobs"]):
        assert set(part["expected"]) == keys and set(part["worst"]) == keys
    ol, cl = data["jobs"]
    assert ol["worst"]["queries"] == 3 and cl["worst"]["queries"] == 3 * 14  # the budgets
    # every CL-S trial starts from the OL answer of its initial condition: counted once
    assert data["total"]["worst"]["queries"] == 3 + 3 * 14 - 3
    assert data["total"]["worst"]["trials"] == 6
    assert ol["worst"]["completion_tokens"] == 3 * 2000  # max_tokens
    usd = ol["worst"]["prompt_tokens"] * 1e-3 + ol["worst"]["completion_tokens"] * 2e-3
    assert ol["worst"]["usd"] == pytest.approx(usd, rel=1e-3)
    # Hydra's basic launcher: one job after another, and the CL job does not wait for the three
    # first answers OL asked (each an assumed request's latency, on trial_workers=auto's 3
    # threads: min(trials, model.max_concurrency))
    shared_waits = 3 * LATENCY_ASSUMED_S / 3
    assert data["total"]["worst"]["wall_s"] == pytest.approx(
        ol["worst"]["wall_s"] + cl["worst"]["wall_s"] - shared_waits, abs=0.2
    )
    assert "TOTAL" in result.stdout and "nothing was sent" in result.stdout
    # the default launcher, two processes: the jobs run side by side, and the CL job asks or
    # waits for its first answers itself (auto still has 3 threads: 16 shared by two jobs is 8)
    side = tmp_path / "side.json"
    with oracle_server({}) as server:
        both = vlmplan(tmp_path, "-m", "env=cube_easy", "planner=ol,cl_short", "trials=3",
                       *litellm_args(server, tmp_path), "hydra.launcher.n_jobs=2",
                       f"hydra.sweep.dir={tmp_path / 'side'}", "estimate=true",
                       f"estimate.out={side}")  # fmt: skip
        assert both.returncode == 0, both.stderr[-3000:]
        assert len(server.requests) == 0
    parallel = json.loads(side.read_text())
    assert parallel["total"]["worst"]["queries"] == data["total"]["worst"]["queries"]
    assert parallel["total"]["worst"]["wall_s"] == pytest.approx(
        max(ol["worst"]["wall_s"], cl["worst"]["wall_s"]), abs=0.2
    )
    # the same sweep folder again, one planner: its total is this command's job alone
    with oracle_server({}) as server:
        again = vlmplan(tmp_path, "-m", "env=cube_easy", "planner=ol", "trials=3",
                        *litellm_args(server, tmp_path), f"hydra.sweep.dir={tmp_path / 'multirun'}",
                        "estimate=true", f"estimate.out={out}")  # fmt: skip
        assert again.returncode == 0, again.stderr[-3000:]
    alone = json.loads(out.read_text())
    assert len(alone["jobs"]) == 1 and alone["total"]["worst"]["queries"] == 3


@pytest.mark.slow
def test_after_a_pilot_the_estimate_of_the_rest_is_within_15_percent_of_its_cost(tmp_path):
    from bench.apiserver import make_answers
    from tests.test_tracking import by_kind, runs

    answers = make_answers(["cube_easy"], ["ol", "cl_short"], 10)
    sweep = ["-m", "env=cube_easy", "planner=ol,cl_short"]
    usage: dict[str, int] = {}
    with oracle_server(answers, usage) as server:
        args = litellm_args(server, tmp_path)
        pilot = vlmplan(tmp_path, *sweep, "trials=5", *args)
        assert pilot.returncode == 0, pilot.stderr[-3000:]
        out = tmp_path / "estimate.json"
        estimated = vlmplan(tmp_path, *sweep, "trials=10", *args, "estimate=true",
                            f"estimate.out={out}")  # fmt: skip
        assert estimated.returncode == 0, estimated.stderr[-3000:]
        sent_before, prompt_before = len(server.requests), usage["prompt_tokens"]
        rest = vlmplan(tmp_path, *sweep, "trials=10", *args)
        assert rest.returncode == 0, rest.stderr[-3000:]
        sent = len(server.requests) - sent_before
        prompt = usage["prompt_tokens"] - prompt_before
    expected = json.loads(out.read_text())["total"]["expected"]
    assert expected["trials"] == 10  # the pilot's 5 per job are recorded: not counted
    trials = by_kind(runs(f"sqlite:///{tmp_path / 'mlflow.db'}")[1], "trial")
    new = [t for t in trials if int(t.data.tags["vlmplan.trial"]) >= 5]
    assert len(new) == 10
    cost = sum(t.data.metrics["cost_usd"] for t in new)
    assert cost > 0
    assert abs(expected["usd"] - cost) <= 0.15 * cost, (expected, cost)
    assert abs(expected["queries"] - sent) <= 0.15 * sent, (expected, sent)
    assert expected["prompt_tokens"] == pytest.approx(prompt, rel=0.15)
