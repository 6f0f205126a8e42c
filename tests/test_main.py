"""The main command runs one scenario and says where the records are."""

from __future__ import annotations

import json
import subprocess
import sys


def test_main_command_runs_a_scenario(tmp_path):
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlmplan",
            "env=cube_easy",
            "model=oracle",
            "planner=cl_short",
            "trials=2",
            f"hydra.run.dir={tmp_path / 'run'}",
            f"cache.dir={tmp_path / 'cache'}",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "cube_easy/oracle/CL-S: GAR 1.000  TCR 1.000  CFP 1.000" in run.stdout
    assert "records:" in run.stdout
    assert (tmp_path / "mlflow.db").exists()  # the default store: mlflow.db where the command runs
    scenario = json.loads((tmp_path / "run" / "scenario.json").read_text())
    assert scenario["n_valid"] == 2 and scenario["budget"] == 14
    trial = json.loads((tmp_path / "run" / "trials" / "01" / "trial.json").read_text())
    assert trial["trial"] == 1 and trial["valid"] and trial["queries"][0]["template"] == "open_loop"


def test_main_command_rejects_a_missing_key_before_any_trial(tmp_path):
    env = {k: v for k, v in __import__("os").environ.items() if k != "OPENAI_API_KEY"}
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlmplan",
            "model=gpt-4.1-mini",
            "trials=1",
            f"hydra.run.dir={tmp_path / 'run'}",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
        timeout=120,
    )
    assert run.returncode == 2 and "OPENAI_API_KEY" in run.stderr
    assert not (tmp_path / "run" / "trials").exists()
