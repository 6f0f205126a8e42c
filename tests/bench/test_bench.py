"""The benchmarks run and print what docs/performance.md reports (figures are not asserted:
they are benchmarks, not timed tests)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bench.figures import ratios

ROOT = Path(__file__).resolve().parents[2]


def _bench(script: str, *args: str, cwd: Path) -> dict:
    """Run ``bench/<script>`` with ``args`` in ``cwd``: the JSON of its last line."""
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / script), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=900,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_bench_run_prints_one_json_line(tmp_path):
    result = _bench("run.py", "--json", "--quick", cwd=tmp_path)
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
    result = _bench("motion.py", "--json", "--conditions", "1", "--passes", "2", cwd=tmp_path)
    assert set(result) == {
        "actions",
        "succeeded",
        "per_action_median_s",
        "per_action_mean_s",
        "robot_s",
    }
    assert result["actions"] >= 50 and result["succeeded"] == result["actions"]


# bench/motion.py's outcomes as the motion stack has given them since the study's motion was
# fixed: the looks (#26), the composed executor (#27) and every speed-up (#30) leave them alone.
MOTION_ACTIONS = 116
MOTION_ROBOT_S = 452.73311956212285


def test_bench_motion_outcomes_are_unchanged(tmp_path):
    """Every action of the benchmark's conditions succeeds and the robot's executed time is the
    pinned one. The benchmark checks it bit for bit; here a relative 1e-9 leaves room for
    another BLAS's rounding while one action planned otherwise moves it by far more."""
    result = _bench("motion.py", "--json", cwd=tmp_path)
    assert (result["actions"], result["succeeded"]) == (MOTION_ACTIONS, MOTION_ACTIONS)
    assert result["robot_s"] == pytest.approx(MOTION_ROBOT_S, rel=1e-9, abs=0)


@pytest.mark.slow
def test_bench_figures_print_each_row_against_its_baseline(tmp_path):
    rows = ("--rows", "tracking_1trial,first_request", "--rounds", "1", "--json")
    result = _bench("figures.py", *rows, cwd=tmp_path)
    figures, ratios = result["figures"], result["ratios"]
    assert figures["tracking_on_s"] > 0 and figures["tracking_off_s"] > 0
    assert set(ratios) == {"tracking_adds_s", "first_request_s"}
    for name, row in ratios.items():
        assert row["measured"] == figures[name]
        assert row["vs_baseline"] == pytest.approx(row["measured"] / row["baseline"])
        assert row["met"] == (row["measured"] <= row["goal"])


def test_a_baseline_may_be_another_figure_and_paper_rows_need_50_trials():
    figures = {"readme_over_tuned": 1.2, "readme_serial_over_tuned": 12.0, "motion_robot_s": 4.0}
    row = ratios(figures, trials=50)["readme_over_tuned"]
    assert row["baseline"] == 12.0 and row["vs_baseline"] == pytest.approx(0.1)
    assert row["goal"] == 1.3 and row["met"] is True
    assert (
        ratios({**figures, "readme_over_tuned": 1.4}, trials=50)["readme_over_tuned"]["met"]
        is False
    )
    assert ratios(figures, trials=8) == {}  # a shrunk sweep: its figures, no ratio
