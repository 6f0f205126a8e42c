"""The summary from an MLflow store written by vlmplan's own Tracker."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from analysis import summary as summary_mod
from vlmplan.metrics import ScenarioMetrics
from vlmplan.tracking import Tracker

ROOT = Path(__file__).resolve().parents[2]
PLANNER = {"horizon": 2, "warm_start": True, "budget": 10}


def scenario(cfg, gar: float, n_valid: int, pos: int, pos_possible: int, finish: bool = True):
    tracker = Tracker(cfg, {"model_string": "x", "endpoint": ""}, PLANNER)
    tracker.start_scenario()
    if finish:
        tracker.finish_scenario(
            ScenarioMetrics(
                GAR=gar, TCR=gar / 2, CFP=gar, PCR=pos / pos_possible if pos_possible else None,
                NCR=0.1, n_valid=n_valid, n_invalid=2 - n_valid if n_valid <= 2 else 0,
                pos=pos, pos_possible=pos_possible, neg=1, neg_possible=10,
            )
        )  # fmt: skip
    return tracker.scenario_run_id


def test_summary_from_mlflow(make_cfg, tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    old = scenario(make_cfg("planner=cl_short"), 0.5, 2, 1, 2)
    new = scenario(make_cfg("planner=cl_short", "seed=1"), 1.0, 2, 2, 2)  # a later run stands
    scenario(make_cfg("planner=ol"), 0.5, 1, 0, 0)  # OL: PCR undefined
    scenario(make_cfg("planner=cl"), 0.0, 2, 0, 4)  # the general planner keeps its name
    scenario(make_cfg("planner=cl_full"), 0.0, 2, 0, 4, finish=False)  # unfinished: left out
    scenario(make_cfg("env=ycb_easy", "planner=cl_half_nws"), 0.0, 0, 0, 0)  # nothing valid

    table = summary_mod.from_mlflow(uri)
    assert list(table.columns) == list(summary_mod.COLUMNS)
    assert table[["env", "planner"]].values.tolist() == [
        ["cube_easy", "OL"], ["cube_easy", "CL-S"], ["cube_easy", "cl"], ["ycb_easy", "CL-H-NWS"]
    ]  # fmt: skip
    short = table[table["planner"] == "CL-S"].iloc[0]
    assert short["scenario_run"] == new and short["scenario_run"] != old
    assert (short["GAR"], short["pos"], short["pos_possible"]) == (1.0, 2, 2)
    ol = table[table["planner"] == "OL"].iloc[0]
    assert pd.isna(ol["PCR"]) and (ol["n_valid"], ol["n_invalid"]) == (1, 1)

    out = tmp_path / "summary.csv"
    summary_mod.write(table, out)
    lines = out.read_text().splitlines()
    assert lines[0] == ",".join(summary_mod.COLUMNS)
    assert lines[1].startswith("cube_easy,oracle,OL,0.5,0.25,0.5,,0.1,1,0,0,1,10,1,")
    back = summary_mod.read(out)
    pd.testing.assert_frame_equal(back, table, check_dtype=False)

    run = subprocess.run(
        [sys.executable, "-m", "analysis", "summary", "--tracking-uri", uri,
         "--out", str(tmp_path / "cli.csv")],
        cwd=ROOT, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert "4 rows" in run.stdout
    assert (tmp_path / "cli.csv").read_text() == out.read_text()


def test_summary_of_nothing_says_so(tmp_path):
    with pytest.raises(summary_mod.SummaryError, match="no MLflow store"):
        summary_mod.from_mlflow(f"sqlite:///{tmp_path / 'absent.db'}")
    assert not (tmp_path / "absent.db").exists()  # reading must not create a store
    run = subprocess.run(
        [sys.executable, "-m", "analysis", "summary", "--out", str(tmp_path / "s.csv")],
        cwd=tmp_path, capture_output=True, text=True,
        env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert run.returncode == 2 and "no MLflow store" in run.stderr
