"""A sweep's jobs run in parallel processes by default (``conf/hydra/launcher/parallel.yaml``),
as many as the cores and memory allow, and under ``trial_workers=auto`` they share
``model.max_concurrency`` (``vlmplan/lanes.py``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from tests.conftest import CONF_DIR, compose_config
from tests.fakeserver import FakeServer, completion
from vlmplan import lanes
from vlmplan.config import resolved_trial_workers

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
    ("overrides", "lanes_at_once", "workers"),
    [
        ([*LITELLM, "trials=50"], 1, 16),
        ([*LITELLM, "trials=50"], 2, 8),  # two jobs at once share the 16
        ([*LITELLM, "trials=50"], 3, 5),  # 15 in flight, never more than 16
        ([*LITELLM, "trials=50"], 32, 1),  # at least one
        ([*LITELLM, "trials=4"], 2, 4),  # never more threads than trials
        ([*LITELLM, "trials=50", "trial_workers=16"], 2, 16),  # an integer as given
        (["model=oracle", "trials=50"], 2, 1),
    ],
)
def test_auto_shares_the_limit_among_the_jobs_running_at_once(overrides, lanes_at_once, workers):
    assert resolved_trial_workers(compose_config(overrides), lanes=lanes_at_once) == workers


def test_outside_a_sweep_a_job_has_the_whole_limit():
    assert lanes.local_lanes() == 1  # no Hydra run at all
    assert resolved_trial_workers(compose_config([*LITELLM, "trials=50"])) == 16


class InFlight:
    """Counts the requests in flight at once; each waits (up to 60 s) until ``n`` have been."""

    def __init__(self, n: int) -> None:
        self.n, self.now, self.most = n, 0, 0
        self.cond = threading.Condition()

    def respond(self, body, index):
        with self.cond:
            self.now += 1
            self.most = max(self.most, self.now)
            self.cond.notify_all()
            self.cond.wait_for(lambda: self.most >= self.n, timeout=60)
            self.now -= 1
        return 200, completion('{"Reasoning": "", "Full Plan": ["pick(red)"]}')


def test_a_sweep_runs_its_jobs_at_once_by_default_within_the_models_limit(tmp_path: Path):
    """Two jobs of 4 trials, a limit of 4: two processes with two trials in flight each. The
    basic launcher would have only two in flight (one job at a time), and a job that took the
    whole limit for itself would have up to eight."""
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
    assert meeting.most == 4  # both jobs' trials were in flight together, and no more
    jobs = sorted((tmp_path / "multirun").glob("*/scenario.json"))
    assert len(jobs) == 2
    assert [json.loads(p.read_text())["trial_workers"] for p in jobs] == [2, 2]
    hydra_cfg = OmegaConf.load(jobs[0].parent / ".hydra" / "hydra.yaml").hydra
    assert "JoblibLauncher" in hydra_cfg.launcher._target_
