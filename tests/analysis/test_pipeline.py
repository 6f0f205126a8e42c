"""A real sweep (oracle and noisy oracle, every task and planner) through summary, report and the
three notebooks."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from analysis import summary as summary_mod
from analysis.summary import PLANNER_ORDER
from analysis.violations import rule_violations, trial_records

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = sorted((ROOT / "analysis").glob("*.ipynb"))


def test_notebooks_are_committed_clean():
    assert {p.stem for p in NOTEBOOKS} == {"tables", "figures", "observations"}
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert cell.outputs == [] and cell.execution_count is None, path.name


@pytest.fixture(scope="module")
def swept(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("sweep")
    run = subprocess.run(
        [sys.executable, "-m", "vlmplan", "-m", "env=glob(*)", "model=oracle,noisy_oracle",
         "planner=ol,cl_full,cl_half,cl_short,cl_half_nws,cl_short_nws", "trials=2",
         "hydra/launcher=joblib", f"cache.dir={work / 'cache'}"],
        cwd=work, capture_output=True, text=True, timeout=1200,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    return work


@pytest.mark.slow
def test_sweep_to_summary_report_and_notebooks(swept):
    uri = f"sqlite:///{swept / 'mlflow.db'}"
    out = swept / "reports"
    for args in (
        ["summary", "--out", str(out / "summary.csv")],
        ["report", "--summary", str(out / "summary.csv"), "--out", str(out)],
    ):
        subprocess.run([sys.executable, "-m", "analysis", *args], cwd=swept, check=True)

    summary = summary_mod.read(out / "summary.csv")
    assert len(summary) == 4 * 2 * 6
    assert set(summary["planner"]) == set(PLANNER_ORDER)
    assert (summary["n_valid"] + summary["n_invalid"] == 2).all()
    oracle = summary[summary["model"] == "oracle"]
    assert (oracle["TCR"] == 1.0).all() and oracle.loc[
        oracle["planner"] == "OL", "PCR"
    ].isna().all()
    names = {p.name for p in out.iterdir()}
    for env in ("cube_easy", "ycb_easy", "ycb_medium", "ycb_hard"):
        assert {f"table_{env}.tex", f"table_{env}.md", f"table_{env}.csv"} <= names
    assert {"fig_cl_vs_ol.png", "fig_horizon.png", "fig_warm_start.png", "fig_scenes.png"} <= names
    assert {"observations.json", "observations.md"} <= names

    records = list(trial_records(uri, "vlmplan", summary["scenario"]))
    assert len(records) == 96
    violations = rule_violations(records)
    assert set(violations["model"]) <= {"oracle", "noisy_oracle"}
    assert (violations["plans_violating"] <= violations["plans"]).all()

    env = {**os.environ, "VLMPLAN_SUMMARY": str(out / "summary.csv"), "MLFLOW_TRACKING_URI": uri}
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        old = os.environ.copy()
        os.environ.update(env)
        try:
            NotebookClient(
                nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(swept)}}
            ).execute()
        finally:
            os.environ.clear()
            os.environ.update(old)
        errors = [o for c in nb.cells for o in c.get("outputs", []) if o.output_type == "error"]
        assert not errors, (path.name, errors)
        shown = [o for c in nb.cells for o in c.get("outputs", []) if o.output_type != "stream"]
        assert shown, path.name
