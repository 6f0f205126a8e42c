"""The benchmarks run and print what docs/performance.md reports (figures are not asserted:
they are benchmarks, not timed tests)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_bench_run_prints_one_json_line(tmp_path):
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "run.py"), "--json", "--quick"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
        check=True,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(result) == {
        "motion_per_action_median_s",
        "render_pair_s",
        "startup_s",
        "trial_wall_median_s",
        "mlflow_records_per_s",
        "latency_speedup",
    }
    assert set(result["trial_wall_median_s"]) == {
        "ol",
        "cl_full",
        "cl_half",
        "cl_short",
        "cl_half_nws",
        "cl_short_nws",
    }
    assert (
        result["render_pair_s"] > 0
        and result["startup_s"] > 0
        and result["mlflow_records_per_s"] > 0
    )
    # --quick: 4 trials
    assert set(result["latency_speedup"]) == {"workers_1_s", "workers_4_s", "speedup"}


@pytest.mark.slow
def test_bench_motion_prints_one_json_line(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "motion.py"),
            "--json",
            "--conditions",
            "1",
            "--passes",
            "2",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
        check=True,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(result) == {
        "actions",
        "succeeded",
        "per_action_median_s",
        "per_action_mean_s",
        "robot_s",
    }
    assert result["actions"] >= 50 and result["succeeded"] == result["actions"]
