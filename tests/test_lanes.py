"""A sweep's jobs run in parallel processes by default (``conf/hydra/launcher/parallel.yaml``),
as many as the cores and memory allow, and under ``trial_workers=auto`` they share
``model.max_concurrency`` (``vlmplan/lanes.py``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from tests.conftest import CONF_DIR, compose_config
from tests.fakeserver import FakeServer, completion
from vlmplan import lanes
from vlmplan.config import auto_in_flight, resolved_trial_workers

GIB = 2**30
LITELLM = ["model=litellm", "model.name=openai/test", "model.api_base=http://127.0.0.1:9/v1"]


@pytest.mark.parametrize(
    ("cores", "memory", "jobs"),
    [
        (2, 24 * GIB, 2),  # this machine: one per core
        (64, 32 * GIB, 10),  # many cores, little memory: one per 3 GiB
        (8, 2 * GIB, 1),  # less than one process's worth: still one
        (4, None, 4),  # memory unknown: the cores decide
    ],
)
def test_default_jobs_is_one_per_core_and_at_most_one_per_3_gib(monkeypatch, cores, memory, jobs):
    monkeypatch.setattr(lanes, "usable_cores", lambda: cores)
    monkeypatch.setattr(lanes, "usable_memory", lambda: memory)
    assert lanes.default_jobs() == jobs


def test_a_cgroup_quota_and_memory_limit_bound_what_is_usable(monkeypatch, tmp_path):
    monkeypatch.setattr(lanes, "_CGROUP", tmp_path)
    (tmp_path / "cpu.max").write_text("150000 100000\n")  # 1.5 cores: one whole core
    (tmp_path / "memory.max").write_text(f"{4 * GIB}\n")
    assert lanes.usable_cores() == 1
    assert lanes.usable_memory() == 4 * GIB
    (tmp_path / "cpu.max").write_text("max 100000\n")  # no quota: the affinity decides
    (tmp_path / "memory.max").write_text("max\n")
    assert lanes.usable_cores() == len(os.sched_getaffinity(0))
    assert lanes.usable_memory() == os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def test_the_default_launcher_is_joblib_with_the_default_job_count():
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="config", return_hydra_config=True)
        basic = compose(
            config_name="config", overrides=["hydra/launcher=basic"], return_hydra_config=True
        )
    launcher = cfg.hydra.launcher
    assert "JoblibLauncher" in launcher._target_
    assert launcher.n_jobs == lanes.default_jobs()
    assert lanes.launcher_lanes(cfg.hydra) == (
        lanes.default_jobs(),
        f"joblib, n_jobs={launcher.n_jobs}",
    )
    assert "BasicLauncher" in basic.hydra.launcher._target_  # one after another, when asked
    assert lanes.launcher_lanes(basic.hydra)[0] == 1


@pytest.mark.parametrize(
    ("overrides", "lanes_at_once", "in_flight"),
    [
        ([*LITELLM, "trials=50"], 1, 16),
        ([*LITELLM, "trials=50"], 2, 8),  # two jobs at once share the 16
        ([*LITELLM, "trials=50"], 3, 5),  # 15 in flight, never more than 16
        ([*LITELLM, "trials=50"], 32, 1),  # at least one
        ([*LITELLM, "trials=50", "model.max_concurrency=4"], 2, 2),
        ([*LITELLM, "trials=50", "trial_workers=16"], 2, None),  # an integer: as given
        (["model=oracle", "trials=50"], 2, None),  # no limit: nothing sent
    ],
)
def test_auto_shares_the_limit_among_the_jobs_running_at_once(overrides, lanes_at_once, in_flight):
    cfg = compose_config(overrides)
    assert auto_in_flight(cfg, lanes=lanes_at_once) == in_flight
    # the trial threads stay min(trials, limit): while some wait, others simulate
    threads = (
        1 if "model=oracle" in overrides else (4 if "model.max_concurrency=4" in overrides else 16)
    )
    assert resolved_trial_workers(cfg) == threads


def test_outside_a_sweep_a_job_has_the_whole_limit():
    assert lanes.local_lanes() == 1  # no Hydra run at all
    assert auto_in_flight(compose_config([*LITELLM, "trials=50"])) == 16


def test_in_flight_at_most_bounds_the_requests_of_every_thread_and_only_in_its_block():
    from vlmplan.models import requests

    assert requests.request_slots() is None
    with requests.in_flight_at_most(2):
        slots = requests.request_slots()
        assert slots is not None and slots.acquire(timeout=0) and slots.acquire(timeout=0)
        assert not slots.acquire(timeout=0)  # a third waits
        slots.release()
        slots.release()
        with requests.in_flight_at_most(None):
            assert requests.request_slots() is None
        assert requests.request_slots() is slots
    assert requests.request_slots() is None


class InFlight:
    """Counts the requests in flight at once, by job (``blue box`` is in Cube-Easy's prompt
    only); each waits (up to 60 s) until ``n`` have been in flight together, and the jobs of
    the requests in flight then are kept."""

    def __init__(self, n: int) -> None:
        self.n, self.now, self.most, self.met = n, Counter(), 0, Counter()
        self.cond = threading.Condition()

    def respond(self, body, index):
        job = "cube_easy" if "blue box" in json.dumps(body["messages"]) else "ycb_easy"
        with self.cond:
            self.now[job] += 1
            if self.now.total() > self.most:
                self.most, self.met = self.now.total(), Counter(self.now)
            self.cond.notify_all()
            self.cond.wait_for(lambda: self.most >= self.n, timeout=60)
            self.now[job] -= 1
        return 200, completion('{"Reasoning": "", "Full Plan": ["pick(red)"]}')


def test_a_sweep_runs_its_jobs_at_once_by_default_within_the_models_limit(tmp_path: Path):
    """Two jobs of 4 trials, a limit of 4: two processes, each with its 4 trials on threads and
    two requests in flight. The basic launcher would have two in flight (one job at a time
    behind the whole limit: the meeting of four never happens), and a job that took the whole
    limit for itself would have up to eight."""
    meeting = InFlight(4)
    with FakeServer(meeting.respond, keep_requests=False) as server:
        result = subprocess.run(
            [
                sys.executable, "-m", "vlmplan", "-m", "env=cube_easy,ycb_easy", "planner=ol",
                "model=litellm", "model.name=openai/x", f"model.api_base={server.url}/v1",
                "model.images=false", "model.max_concurrency=4", "trials=4",
                "hydra.launcher.n_jobs=2", "tracking.enabled=false",
                f"cache.dir={tmp_path / 'cache'}", f"hydra.sweep.dir={tmp_path / 'multirun'}",
            ],  # fmt: skip
            cwd=tmp_path, capture_output=True, text=True, timeout=600,
            env={**os.environ, "OPENAI_API_KEY": "sk-test"},
        )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert meeting.most == 4  # four in flight at once, and no more
    assert meeting.met == Counter(cube_easy=2, ycb_easy=2)  # both jobs, each within its share
    jobs = sorted((tmp_path / "multirun").glob("*/scenario.json"))
    assert len(jobs) == 2
    records = [json.loads(p.read_text()) for p in jobs]
    assert [(r["trial_workers"], r["requests_in_flight_max"]) for r in records] == [(4, 2)] * 2
    hydra_cfg = OmegaConf.load(jobs[0].parent / ".hydra" / "hydra.yaml").hydra
    assert "JoblibLauncher" in hydra_cfg.launcher._target_
