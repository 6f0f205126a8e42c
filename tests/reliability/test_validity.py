"""A sweep's numbers are never silently wrong: scenario identity, reruns of what the service
broke, jobs that must stop, the OL -> CL pairing, and replies that are not a complete plan.
Every server here is a FakeServer on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from analysis import summary as summary_mod
from analysis.observations import observations
from analysis.sentences import sentence
from tests.fakeserver import FakeServer, completion
from tests.test_tracking import by_kind, runs
from vlmplan.run import run_scenario
from vlmplan.scenario import scenario_of

ROOT = Path(__file__).resolve().parents[2]
PLAN = json.dumps(
    {
        "Reasoning": "one box",
        "Full Plan": [
            "pick(['red_box'], {})",
            "place(['red_box'], {'x': 0.0, 'y': 0.25, 'theta': 0.0})",
        ],
    }
)


def vlmplan(work: Path, *overrides: str, env: dict | None = None, timeout: float = 600):
    return subprocess.run(
        [sys.executable, "-m", "vlmplan", *overrides, f"cache.dir={work / 'cache'}"],
        cwd=work, capture_output=True, text=True, timeout=timeout, env=env,
    )  # fmt: skip


def llm(url: str, *more: str) -> list[str]:
    return [
        "model=litellm",
        "model.name=openai/test-model",
        f"model.api_base={url}/v1",
        "model.images=false",
        *more,
    ]


# -- 1. scenario identity ------------------------------------------------------------------------
@pytest.mark.slow
def test_horizon_and_warm_start_sweeps_give_one_row_each(tmp_path):
    for sweep in (
        ["planner=cl", "planner.horizon=2,full"],
        ["planner=cl_short", "warm_start=on,off"],
    ):
        run = vlmplan(tmp_path, "-m", "env=cube_easy", "model=noisy_oracle", "trials=2", *sweep)
        assert run.returncode == 0, run.stderr[-3000:]
    table = summary_mod.from_mlflow(f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert sorted(table["planner"]) == ["CL-F", "CL-N2", "CL-S", "CL-S-NWS"]
    assert table["scenario"].nunique() == 4 and (table["n_valid"] == 2).all()


def test_everything_that_changes_answers_is_in_the_scenario_key(make_cfg):
    def key(*overrides):
        return scenario_of(make_cfg(*overrides)).key

    base = key("model=litellm", "model.name=a")
    assert base != key("model=litellm", "model.name=b")
    assert base != key("model=litellm", "model.name=a", "model.api_base=http://127.0.0.1:1/v1")
    assert base == key("model=litellm", "model.name=a", "model.timeout=3", "trials=5")
    assert key("model=noisy_oracle") != key("model=noisy_oracle", "model.swap_prob=0.5")
    assert key("model=replay", "model.source=r1") != key("model=replay", "model.source=r2")
    assert key("planner=cl_short") == key("planner=cl", "planner.horizon=short")
    assert key("planner=cl_short") != key("planner=cl_short", "warm_start=off")
    assert key("render.width=320") != key("render.width=640")
    s = scenario_of(make_cfg("model=litellm", "model.name=openai/gpt-4o", "planner=cl_half_nws"))
    assert s.label == "cube_easy/openai/gpt-4o/CL-H-NWS"
    ol, cl = scenario_of(make_cfg("planner=ol")), scenario_of(make_cfg("planner=cl_full"))
    assert ol.pair_key == cl.pair_key and ol.key != cl.key  # paired, never merged
    replay = scenario_of(make_cfg("model=replay", "model.source=r1"))
    assert replay.model_label == "replay[source=r1]"


# -- 2. reruns and failures of the service -------------------------------------------------------
@pytest.mark.parametrize("clock_back_s", [0.0, 3600.0], ids=["", "the clock an hour back"])
def test_a_rerun_runs_again_the_trials_the_service_broke(
    make_cfg, tmp_path, monkeypatch, clock_back_s
):
    """Also after the clock steps back between the jobs: a trial's latest record is that of
    the latest attempt (``vlmplan.attempt``), not of the latest start time."""
    up = {"on": False}

    def respond(body, n):
        return (200, completion(PLAN)) if up["on"] else (503, {"error": {"message": "down"}})

    with FakeServer(respond) as server:
        cfg = make_cfg(*llm(server.url, "model.num_retries=0"), "planner=ol")
        first = run_scenario(cfg, tmp_path / "a")
        assert first.metrics.n_invalid == 2
        assert {r.invalid_cause for r in first.records} == {"service"}
        up["on"] = True
        real = time.time
        monkeypatch.setattr(time, "time", lambda: real() - clock_back_s)
        second = run_scenario(cfg, tmp_path / "b")
        assert [r.trial for r in second.records] == [0, 1] and second.metrics.n_invalid == 0
        third = run_scenario(cfg, tmp_path / "c")  # nothing left: nothing asked again
        monkeypatch.setattr(time, "time", real)
        assert third.records == () and len(server.requests) == 4
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    (scenario,) = by_kind(runs(uri)[1], "scenario")
    assert scenario.info.status == "FINISHED" and scenario.data.metrics["n_invalid"] == 0
    table = summary_mod.from_mlflow(uri)
    assert table[["n_valid", "n_invalid"]].values.tolist() == [[2, 0]]


@pytest.mark.parametrize(
    ("launcher", "at_once"),
    [("hydra/launcher=basic", 1), ("hydra.launcher.n_jobs=2", 2)],  # the default: joblib
)
def test_a_refused_key_stops_the_sweep_at_once(tmp_path, launcher, at_once):
    with FakeServer(lambda body, n: (401, {"error": {"message": "invalid api key"}})) as server:
        env = {**os.environ, "OPENAI_API_KEY": "sk-wrong-key-for-this-test"}
        run = vlmplan(
            tmp_path, "-m", "model=gpt-4.1-mini", f"model.api_base={server.url}/v1",
            "model.images=false", "planner=ol,cl_short,cl_half", "trials=10", "trial_workers=2",
            launcher, f"hydra.sweep.dir={tmp_path / 'sweep'}", env=env,
        )  # fmt: skip
    assert run.returncode == 3, run.stderr[-2000:]
    assert "the key was refused" in run.stderr and "OPENAI_API_KEY" in run.stderr
    # the first trials of the jobs running at once, not 3 x 10 trials: no later job starts
    assert len(server.requests) <= 2 * at_once
    assert len(list((tmp_path / "sweep").glob("[0-9]_*"))) <= at_once


# -- 2. interrupted and concurrent jobs ----------------------------------------------------------
@pytest.mark.slow
def test_ctrl_c_of_a_threaded_job_then_a_rerun_finishes_the_scenario(tmp_path):
    def respond(body, n):
        return 200, completion(PLAN), 0.0 if n < 2 else 3.0  # the rest are slow: caught mid-way

    with FakeServer(respond) as server:
        args = [*llm(server.url), "planner=ol", "trials=6", "trial_workers=2"]
        proc = subprocess.Popen(
            [sys.executable, "-m", "vlmplan", *args, f"cache.dir={tmp_path / 'cache'}",
             f"hydra.run.dir={tmp_path / 'run'}"],
            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        deadline = time.monotonic() + 120
        while len(server.requests) < 3 and time.monotonic() < deadline:
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=120)
        assert proc.returncode != 0
        uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
        (scenario,) = by_kind(runs(uri)[1], "scenario")
        assert scenario.info.status == "FAILED"
        rerun = vlmplan(tmp_path, *args)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    all_runs = runs(uri)[1]
    (scenario,) = by_kind(all_runs, "scenario")
    assert scenario.info.status == "FINISHED" and scenario.data.metrics["n_valid"] == 6
    finished = [r for r in by_kind(all_runs, "trial") if r.info.status == "FINISHED"]
    assert sorted(int(r.data.tags["vlmplan.trial"]) for r in finished) == list(range(6))


@pytest.mark.slow
def test_two_identical_sweeps_at_once_run_each_trial_once(tmp_path):
    # Each answer takes 2 s, so the first job is still running when the second starts.
    with FakeServer(lambda body, n: (200, completion(PLAN), 2.0)) as server:
        args = [*llm(server.url), "planner=ol", "trials=3"]
        cmd = [sys.executable, "-m", "vlmplan", *args, f"cache.dir={tmp_path / 'cache'}"]
        procs = [
            subprocess.Popen(
                [*cmd, f"hydra.run.dir={tmp_path / f'run{i}'}"],
                cwd=tmp_path,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )  # fmt: skip
            for i in range(2)
        ]
        outputs = [p.communicate(timeout=600) for p in procs]
    assert len(server.requests) == 3
    assert [p.returncode for p in procs] == [0, 0], outputs
    assert any("is running this scenario; waiting" in err for _, err in outputs)
    trials = by_kind(runs(f"sqlite:///{tmp_path / 'mlflow.db'}")[1], "trial")
    assert sorted(int(r.data.tags["vlmplan.trial"]) for r in trials) == [0, 1, 2]
    assert all(r.info.status == "FINISHED" for r in trials)


# -- 3. the OL -> CL pairing ---------------------------------------------------------------------
def test_closed_loop_starts_from_open_loops_answer_with_the_cache_off(make_cfg, tmp_path):
    def respond(body, n):  # every answer differs: only pairing can make two first plans equal
        return 200, completion(PLAN.replace("one box", f"answer {n}"))

    with FakeServer(respond) as server:
        common = [*llm(server.url), "cache.enabled=false", "trials=3"]
        ol = run_scenario(make_cfg(*common, "planner=ol"), tmp_path / "ol")
        cl = run_scenario(make_cfg(*common, "planner=cl_full"), tmp_path / "cl")
    for a, b in zip(ol.records, cl.records, strict=True):
        assert a.first_plan_from == "fresh" and b.queries[0].response == a.queries[0].response
        assert b.first_plan_from.startswith(f"cube_easy/openai/test-model[api_base={server.url}")
        assert f"OL trial {a.trial:02d}" in b.first_plan_from
        assert b.queries[0].reused_from == b.first_plan_from and b.queries[0].cost_usd == 0.0
    trials = by_kind(runs(f"sqlite:///{tmp_path / 'mlflow.db'}")[1], "trial")
    first = {r.data.tags["vlmplan.first_answer"] for r in trials}
    assert len(first) == 3  # one first answer per initial condition, shared by both planners
    table = summary_mod.from_mlflow(f"sqlite:///{tmp_path / 'mlflow.db'}")
    row = table[table["planner"] == "CL-F"].iloc[0]
    assert (row["first_plan_pairs"], row["first_plan_shared"]) == (3, 3)
    (obs,) = [
        o for o in observations(table) if o["question"] == "cl_vs_ol" and o["metric"] == "GAR"
    ]
    assert (obs["first_plan_pairs"], obs["first_plan_shared"]) == (3, 3)
    assert "Paired: 3 of 3 CL-F trials start from their OL trial's first plan." in sentence(obs)


def test_a_shared_first_answer_is_charged_to_every_planner_that_uses_it(make_cfg, tmp_path):
    """usd_per_completed must not depend on which job asked first: the CL trial that reuses
    OL's first answer records 0 spent (it sent nothing) but carries the answer's price as
    shared_cost_usd, and its charged_usd counts it."""
    with FakeServer(lambda body, n: (200, completion(PLAN, 1000, 100))) as server:
        common = [*llm(server.url), "cache.enabled=false", "trials=2",
                  "model.price_per_mtok=[1.0,2.0]"]  # fmt: skip
        ol = run_scenario(make_cfg(*common, "planner=ol"), tmp_path / "ol")
        cl = run_scenario(make_cfg(*common, "planner=cl_full"), tmp_path / "cl")
    for a, b in zip(ol.records, cl.records, strict=True):
        asked = a.queries[0].cost_usd
        assert asked == pytest.approx(1000 * 1e-6 + 100 * 2e-6)
        assert b.queries[0].cost_usd == 0.0 and b.queries[0].shared_cost_usd == asked
        assert b.charged_usd == pytest.approx(asked + sum(q.cost_usd for q in b.queries[1:]))
        assert a.charged_usd == asked


# -- 4. replies that are not a complete plan -----------------------------------------------------
def _one_trial(make_cfg, tmp_path, respond, *more):
    with FakeServer(respond) as server:
        cfg = make_cfg(*llm(server.url), "planner=ol", "trials=1", *more)
        result = run_scenario(cfg, tmp_path / "run")
    return result.records[0], server


def test_a_reply_cut_at_the_token_limit_is_a_truncated_generation_failure(make_cfg, tmp_path):
    cut = completion(PLAN)
    cut["choices"][0]["finish_reason"] = "length"
    record, _ = _one_trial(make_cfg, tmp_path, lambda body, n: (200, cut))
    assert record.valid and record.generation_failures == 1 and record.actions == ()
    assert record.queries[0].finish_reason == "length"
    assert "truncated" in record.queries[0].parse_error


def test_a_plan_sent_as_a_tool_call_is_read_from_its_arguments(make_cfg, tmp_path):
    reply = completion("")
    message = reply["choices"][0]["message"]
    message["content"] = None
    message["tool_calls"] = [
        {"id": "c1", "type": "function", "function": {"name": "plan", "arguments": PLAN}}
    ]
    reply["choices"][0]["finish_reason"] = "tool_calls"
    record, _ = _one_trial(make_cfg, tmp_path, lambda body, n: (200, reply))
    assert record.generation_failures == 0 and record.actions[0].action == "pick(['red_box'], {})"


def test_an_unknown_primitive_is_a_generation_failure(make_cfg, tmp_path):
    text = json.dumps({"Full Plan": ["pick(['red_box'], {})", "jump(['red_box'], {})"]})
    record, _ = _one_trial(make_cfg, tmp_path, lambda body, n: (200, completion(text)))
    assert record.generation_failures == 1 and record.actions == ()
    assert "unknown primitive 'jump'" in record.queries[0].parse_error


def test_a_filtered_reply_is_named_in_the_notes(make_cfg, tmp_path):
    filtered = completion("I cannot help with that.")
    filtered["choices"][0]["finish_reason"] = "content_filter"
    record, _ = _one_trial(make_cfg, tmp_path, lambda body, n: (200, filtered))
    assert record.queries[0].finish_reason == "content_filter"
    assert "query 0: finish_reason 'content_filter'" in record.notes
    assert record.valid and record.generation_failures == 1


def _empty(completion_tokens=None):
    reply = completion("")
    if completion_tokens is None:
        del reply["usage"]
    else:
        reply["usage"]["completion_tokens"] = completion_tokens
    return reply


@pytest.mark.parametrize("retries", [3, 0])
def test_an_empty_completion_is_the_service_failing(make_cfg, tmp_path, retries):
    """Two empty 200 replies (no text, no completion token), then a plan."""

    def respond(body, n):
        return (200, _empty(0 if n == 0 else None)) if n < 2 else (200, completion(PLAN))

    record, server = _one_trial(
        make_cfg, tmp_path, respond, f"model.num_retries={retries}", "model.backoff_base_s=0.01"
    )
    if retries:
        assert record.valid and record.actions_executed == 2 and len(server.requests) == 3
    else:
        assert not record.valid and record.invalid_cause == "service"
        assert f"empty completion from {server.url}/v1" in record.invalid_reason
        assert record.generation_failures == 0 and len(server.requests) == 1


def test_an_empty_reply_is_never_cached(make_cfg, tmp_path):
    """Text-free but with completion tokens (all spent on thinking): the model's own failure,
    asked again by a rerun rather than served from the cache."""
    with FakeServer(lambda body, n: (200, _empty(50))) as server:
        cfg = make_cfg(*llm(server.url), "planner=ol", "trials=1", "rerun=true")
        for out in ("a", "b"):
            record = run_scenario(cfg, tmp_path / out).records[0]
            assert record.valid and record.generation_failures == 1
            # the rerun's first answer is asked again, not reused: an empty one is not stored
    assert len(server.requests) == 2
