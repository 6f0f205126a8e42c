"""Replay of a recorded noisy-oracle scenario reproduces every trial's metrics."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def _run(cwd, *overrides):
    return subprocess.run(
        [sys.executable, "-m", "vlmplan", *overrides],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.slow
def test_replay_reproduces_a_recorded_noisy_oracle_scenario(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    first = _run(
        tmp_path,
        "env=ycb_medium",
        "model=noisy_oracle",
        "model.seed=5",
        "planner=cl_short",
        "trials=3",
        f"tracking.uri={uri}",
        f"hydra.run.dir={tmp_path / 'a'}",
        "render.width=160",
        "render.height=120",
    )
    assert first.returncode == 0, first.stderr[-3000:]
    source = json.loads((tmp_path / "a" / "scenario.json").read_text())
    replay = _run(
        tmp_path,
        "env=ycb_medium",
        "model=replay",
        f"model.source={source['mlflow_run_id']}",
        "planner=cl_short",
        "trials=3",
        f"tracking.uri={uri}",
        f"hydra.run.dir={tmp_path / 'b'}",
        "tracking.experiment=replays",
    )
    assert replay.returncode == 0, replay.stderr[-3000:]
    again = json.loads((tmp_path / "b" / "scenario.json").read_text())
    for key in (
        "GAR",
        "TCR",
        "CFP",
        "PCR",
        "NCR",
        "n_valid",
        "n_invalid",
        "pos",
        "pos_possible",
        "neg",
        "neg_possible",
    ):
        assert again[key] == source[key], key
    for i in range(3):
        a = json.loads((tmp_path / "a" / "trials" / f"{i:02d}" / "trial.json").read_text())
        b = json.loads((tmp_path / "b" / "trials" / f"{i:02d}" / "trial.json").read_text())
        assert a["metrics"] == b["metrics"] and [x["feedback"] for x in a["actions"]] == [
            x["feedback"] for x in b["actions"]
        ]
        assert [q["response"] for q in a["queries"]] == [q["response"] for q in b["queries"]]
        assert all(q["cache_hit"] for q in b["queries"]) and not b["notes"]
    assert "differ" not in replay.stderr


def test_replay_refuses_a_source_of_another_planner(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    first = _run(
        tmp_path,
        "env=cube_easy",
        "model=oracle",
        "planner=ol",
        "trials=1",
        f"tracking.uri={uri}",
        f"hydra.run.dir={tmp_path / 'a'}",
    )
    assert first.returncode == 0, first.stderr[-3000:]
    source = json.loads((tmp_path / "a" / "scenario.json").read_text())["mlflow_run_id"]
    wrong = _run(
        tmp_path,
        "env=cube_easy",
        "model=replay",
        f"model.source={source}",
        "planner=cl_short",
        "trials=1",
        f"tracking.uri={uri}",
        f"hydra.run.dir={tmp_path / 'b'}",
    )
    assert wrong.returncode == 2 and "recorded planner=ol" in wrong.stderr
    missing = _run(
        tmp_path,
        "model=replay",
        "model.source=0123456789abcdef",
        f"tracking.uri={uri}",
        f"hydra.run.dir={tmp_path / 'c'}",
    )
    assert missing.returncode == 2 and "no such run" in missing.stderr
