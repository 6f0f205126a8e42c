"""A bad configuration stops the command before any trial, naming the key and what is allowed."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

CASES = [
    # (override, what the message must name)
    ("env=cube_hard", ["env", "cube_easy", "ycb_hard"]),
    ("model=gpt-5-turbo", ["model", "oracle", "gpt-4.1-mini"]),
    ("planner=cl_medium", ["planner", "cl_short", "ol"]),
    ("planner.horizon=0", ["planner.horizon", "full, half, short or an integer >= 1"]),
    ("horizon=long", ["horizon", "full", "short"]),
    ("trials=0", ["trials", "1 to 50"]),
    ("trials=51", ["trials", "1 to 50"]),
    ("trial_workers=0", ["trial_workers", "at least 1"]),
    ("model.timeout=0", ["model.timeout", "positive"]),
    ("model=gpt-4.1-mini", ["OPENAI_API_KEY"]),
    ("env_file=/nonexistent/keys.env", ["env_file", "cannot read"]),
    ("trials=many", ["trials", "many"]),
]


@pytest.mark.parametrize(("override", "named"), CASES, ids=[c[0] for c in CASES])
def test_bad_config_fails_before_any_trial(override, named, tmp_path):
    env = {
        k: v for k, v in os.environ.items() if k not in ("OPENAI_API_KEY", "MLFLOW_TRACKING_URI")
    }
    run = subprocess.run(
        [sys.executable, "-m", "vlmplan", override, *([] if "trials" in override else ["trials=1"])],
        cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert run.returncode != 0
    message = run.stdout + run.stderr
    for word in named:
        assert word in message, (word, message[-2000:])
    assert "Traceback" not in message
    assert not (tmp_path / "mlflow.db").exists() and not list(tmp_path.rglob("trial.json"))
