"""``trial_workers=auto``, the default: as many trials at once as a model behind an API allows
(``model.max_concurrency``), one for a scripted or local model; an integer as given."""

from __future__ import annotations

import json
import threading

import pytest

from tests.conftest import compose_config
from tests.fakeserver import FakeServer, completion
from vlmplan.config import ConfigError, resolved_trial_workers, validate
from vlmplan.run import run_scenario
from vlmplan.scenario import scenario_of

LITELLM = ["model=litellm", "model.name=openai/test", "model.api_base=http://127.0.0.1:9/v1"]


@pytest.mark.parametrize(
    ("overrides", "workers"),
    [
        ([*LITELLM, "trials=50"], 16),  # the schema's max_concurrency
        ([*LITELLM, "trials=5"], 5),  # never more threads than trials
        ([*LITELLM, "trials=50", "model.max_concurrency=4"], 4),
        (["model=gpt-4.1-mini", "trials=50"], 16),
        (["model=oracle", "trials=50"], 1),
        (["model=noisy_oracle", "trials=50"], 1),
        (["model=smollm2", "trials=50"], 1),
        (["model=replay", "model.source=abc", "trials=50"], 1),
        (["model=oracle", "trials=50", "trial_workers=3"], 3),  # an integer as given
        ([*LITELLM, "trials=50", "trial_workers=2"], 2),
    ],
)
def test_auto_resolves_to_the_model_limit_or_one(overrides, workers):
    cfg = compose_config(overrides)
    assert cfg.trial_workers == "auto" or "trial_workers" in " ".join(overrides)
    assert resolved_trial_workers(cfg) == workers


@pytest.mark.parametrize(
    ("override", "named"),
    [
        ("trial_workers=some", ["trial_workers", "auto"]),
        ("trial_workers=0", ["trial_workers", "at least 1"]),
        ("model.max_concurrency=0", ["model.max_concurrency", "at least 1"]),
    ],
)
def test_bad_worker_settings_fail_validation(override, named):
    cfg = compose_config([*LITELLM, override])
    with pytest.raises(ConfigError) as err:
        validate(cfg)
    assert all(word in str(err.value) for word in named)


def test_workers_and_concurrency_limit_are_not_part_of_the_scenario_key():
    base = scenario_of(compose_config(LITELLM))
    for extra in ("trial_workers=3", "model.max_concurrency=2"):
        other = scenario_of(compose_config([*LITELLM, extra]))
        assert (other.key, other.label) == (base.key, base.label)


class Meeting:
    """A server's answers that wait (up to 60 s) until ``n`` requests have been in flight at
    once: a job whose trials run one at a time meets no one."""

    def __init__(self, n: int) -> None:
        self.n, self.in_flight, self.most = n, 0, 0
        self.cond = threading.Condition()

    def respond(self, body, index):
        with self.cond:
            self.in_flight += 1
            self.most = max(self.most, self.in_flight)
            self.cond.notify_all()
            self.cond.wait_for(lambda: self.most >= self.n, timeout=60)
            self.in_flight -= 1
        return 200, completion('{"Full Plan": []}')


def test_a_litellm_job_runs_its_trials_at_once_by_default(make_cfg, tmp_path):
    meeting = Meeting(2)
    with FakeServer(meeting.respond) as server:
        cfg = make_cfg(
            "model=litellm", "model.name=openai/test", f"model.api_base={server.url}/v1",
            "planner=ol", "trials=2", "tracking.enabled=false", "cache.enabled=false",
        )  # fmt: skip
        result = run_scenario(cfg, tmp_path / "out")
    assert meeting.most == 2  # both trials' requests were in flight together
    assert len(server.requests) == 2 and all(r.valid for r in result.records)
    scenario = json.loads((result.out_dir / "scenario.json").read_text())
    assert scenario["trial_workers"] == 2  # auto, as it ran
