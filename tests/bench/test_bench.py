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
        "render_concurrency",
        "startup_s",
        "trial_wall_median_s",
        "mlflow_record",
        "latency",
    }
    assert set(result["trial_wall_median_s"]) == {
        "ol",
        "cl_full",
        "cl_half",
        "cl_short",
        "cl_half_nws",
        "cl_short_nws",
    }
    assert result["render_pair_s"] > 0 and result["startup_s"] > 0
    assert set(result["render_concurrency"]) == {"1", "4"}  # --quick: 4 threads
    for store in ("sqlite", "server"):
        record = result["mlflow_record"][store]
        assert 0 < record["handover_max_s"] < record["write_per_trial_s"] <= record["all_s"]
    latency = result["latency"]  # --quick: 4 trials at 1 and 4 workers, and the 8-trial pair
    assert set(latency) == {
        "workers_1",
        "workers_4",
        "tracking_on_8",
        "tracking_off_8",
        "speedup",
        "tracking_cost_8_s",
    }
    assert latency["workers_1"]["wall_s"] > 4 * 0.5  # four 0.5 s waits one after another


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


@pytest.mark.slow
def test_bench_figures_print_each_row_against_its_baseline(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "figures.py"),
            "--rows",
            "tracking_1trial,first_request",
            "--rounds",
            "1",
            "--json",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
        check=True,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    figures, ratios = result["figures"], result["ratios"]
    assert figures["tracking_on_s"] > 0 and figures["tracking_off_s"] > 0
    assert set(ratios) == {"tracking_adds_s", "first_request_s"}
    for name, row in ratios.items():
        assert row["measured"] == figures[name]
        assert row["vs_baseline"] == pytest.approx(row["measured"] / row["baseline"])
        assert row["met"] == (row["measured"] <= row["goal"])
