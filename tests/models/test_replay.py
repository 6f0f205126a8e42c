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


def _record_source(make_cfg, tmp_path, *planner: str) -> tuple[str, object]:
    """An oracle scenario recorded in the test's store: its run id and the MLflow client."""
    from mlflow.tracking import MlflowClient

    from vlmplan.run import run_scenario

    cfg = make_cfg("model=oracle", *planner)
    result = run_scenario(cfg, tmp_path / "source")
    return result.scenario_run_id, MlflowClient(tracking_uri=cfg.tracking.uri)


def _replay_ready(make_cfg, source: str, *planner: str):
    from vlmplan.models import build_model

    model = build_model(make_cfg("model=replay", f"model.source={source}", *planner).model, None)
    model.check_ready()
    return model


def test_replay_compares_the_whole_planner_not_its_id(make_cfg, tmp_path):
    """The general planner ``cl`` has one id for every horizon and warm start; before, a replay
    with another horizon was accepted because the ids matched."""
    from vlmplan.models.base import ModelConfigError
    from vlmplan.tasks import get_task

    source, _ = _record_source(make_cfg, tmp_path, "planner=cl", "planner.horizon=2")
    assert len(_replay_ready(make_cfg, source, "planner=cl", "planner.horizon=2").recorded) == 2
    k = get_task("cube_easy").k  # the full horizon
    with pytest.raises(ModelConfigError, match=rf"recorded planner=cl, horizon=2, .* horizon={k},"):
        _replay_ready(make_cfg, source, "planner=cl", "planner.horizon=full")
    with pytest.raises(
        ModelConfigError, match="warm_start=True, budget=.*, but .* warm_start=False"
    ):
        _replay_ready(make_cfg, source, "planner=cl", "planner.horizon=2", "warm_start=off")
    with pytest.raises(ModelConfigError, match="recorded planner=cl, .* planner=ol"):
        _replay_ready(make_cfg, source, "planner=ol")
    budget = k  # the study's 2k/N for N = 2
    assert len(_replay_ready(make_cfg, source, "planner=cl", "planner.horizon=2",
                             f"planner.budget={budget}").recorded) == 2  # fmt: skip
    with pytest.raises(ModelConfigError, match=rf"budget={budget}, but .* budget=3"):
        _replay_ready(make_cfg, source, "planner=cl", "planner.horizon=2", "planner.budget=3")


def test_a_source_trial_json_that_is_not_a_record_is_a_clear_error(make_cfg, tmp_path):
    """Not JSON, fields missing, not an object: before, a JSONDecodeError, KeyError or
    ValueError traceback from deep in the store code."""
    from pathlib import Path

    from vlmplan.models.base import ModelConfigError
    from vlmplan.store import PARENT

    source, client = _record_source(make_cfg, tmp_path, "planner=ol", "trials=1")
    (trial,) = client.search_runs(
        [client.get_run(source).info.experiment_id], f"tags.`{PARENT}` = '{source}'"
    )
    artifacts = Path(trial.info.artifact_uri.removeprefix("file://"))
    for text in ("{not json", '{"trial": 0}', "[]", '"trial"'):
        (artifacts / "trial.json").write_text(text, encoding="utf-8")
        with pytest.raises(ModelConfigError) as err:
            _replay_ready(make_cfg, source, "planner=ol", "trials=1")
        message = str(err.value)
        assert f"model.source={source}" in message and trial.info.run_id in message, text
        assert "trial.json" in message and "not a trial record" in message, text
