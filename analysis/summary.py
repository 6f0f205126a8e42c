"""The summary: one row per scenario (task environment x model) and planner.

It is made from the MLflow store (the scenario runs' metrics and correction counts) or read from
a CSV, which may come from elsewhere: a published table has rates and ``n_valid`` but no
correction counts, and every function downstream accepts that.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any

import pandas as pd

log = logging.getLogger(__name__)

RATES = ("GAR", "TCR", "CFP", "PCR", "NCR")
COUNTS = ("pos", "pos_possible", "neg", "neg_possible")
COLUMNS = ("env", "model", "planner", *RATES, "n_valid", *COUNTS, "n_invalid", "scenario_run")
REQUIRED = ("env", "model", "planner", *RATES, "n_valid")

# The study's labels for the planner presets; any other planner keeps its own name.
PLANNER_LABELS = {
    "ol": "OL",
    "cl_full": "CL-F",
    "cl_half": "CL-H",
    "cl_short": "CL-S",
    "cl_half_nws": "CL-H-NWS",
    "cl_short_nws": "CL-S-NWS",
}
PLANNER_ORDER = ("OL", "CL-F", "CL-H", "CL-S", "CL-H-NWS", "CL-S-NWS")
ENV_ORDER = ("cube_easy", "ycb_easy", "ycb_medium", "ycb_hard")


class SummaryError(ValueError):
    """A summary that cannot be analysed, with what is wrong in it."""


def default_tracking_uri() -> str:
    """As the pipeline writes: ``MLFLOW_TRACKING_URI``, else ``mlflow.db`` in this directory."""
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{Path.cwd() / 'mlflow.db'}"


def store_exists(uri: str) -> bool:
    """False for a SQLite file that is not there (reading would create an empty store)."""
    return not uri.startswith("sqlite:///") or Path(uri[len("sqlite:///") :]).exists()


def planner_label(planner_id: str) -> str:
    return PLANNER_LABELS.get(planner_id, planner_id)


def from_mlflow(tracking_uri: str | None = None, experiment: str = "vlmplan") -> pd.DataFrame:
    """The finished scenario runs of ``experiment``; where a scenario and planner was run more
    than once (a config changed, ``rerun=true``), the latest run stands and the others are
    logged."""
    from vlmplan.tracking import KIND, open_experiment, search_all_runs

    uri = tracking_uri or default_tracking_uri()
    if not store_exists(uri):
        raise SummaryError(f"no MLflow store at {uri} (run a sweep, or pass --tracking-uri)")
    client, experiment_id = open_experiment(uri, experiment)
    if experiment_id is None:
        raise SummaryError(f"no experiment {experiment!r} in {uri}")
    runs = search_all_runs(
        client, experiment_id, f"tags.`{KIND}` = 'scenario' and attributes.status = 'FINISHED'"
    )
    latest: dict[tuple[str, str, str], Any] = {}
    for run in sorted(runs, key=lambda r: r.info.start_time):
        p = run.data.params
        key = (p["env"], p["model"], planner_label(p["planner"]))
        if key in latest:
            log.info("%s: a later scenario run replaces %s", "/".join(key), latest[key].info.run_id)
        latest[key] = run
    rows = []
    for (env, model, planner), run in latest.items():
        m = run.data.metrics
        row: dict[str, object] = {"env": env, "model": model, "planner": planner}
        row.update({k: m.get(k, math.nan) for k in RATES})
        row.update({k: int(m.get(k, 0)) for k in ("n_valid", *COUNTS, "n_invalid")})
        row["scenario_run"] = run.info.run_id
        rows.append(row)
    if not rows:
        raise SummaryError(f"no finished scenario run in experiment {experiment!r} of {uri}")
    return order(pd.DataFrame(rows, columns=list(COLUMNS)))


def order(summary: pd.DataFrame) -> pd.DataFrame:
    """Rows by task environment, model, then the study's planner order."""

    def rank(values: pd.Series, known: tuple[str, ...]) -> pd.Series:
        return values.map(lambda v: (known.index(v), "") if v in known else (len(known), v))

    keys = pd.DataFrame(
        {
            "env": rank(summary["env"], ENV_ORDER),
            "model": summary["model"],
            "planner": rank(summary["planner"], PLANNER_ORDER),
        }
    )
    index = sorted(summary.index, key=lambda i: tuple(keys.loc[i]))
    return summary.loc[index].reset_index(drop=True)


def read(path: str | Path) -> pd.DataFrame:
    """A summary CSV: ours, or an external one with at least ``REQUIRED`` columns."""
    try:
        summary = pd.read_csv(path, dtype={"env": str, "model": str, "planner": str})
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        raise SummaryError(f"cannot read the summary {path}: {err}") from err
    missing = [c for c in REQUIRED if c not in summary.columns]
    if missing:
        raise SummaryError(f"{path}: missing columns {missing}; a summary needs {list(REQUIRED)}")
    for column in (*RATES, "n_valid", *COUNTS):
        if column in summary.columns:
            summary[column] = pd.to_numeric(summary[column], errors="coerce")
    bad = summary[(summary[list(RATES)] < 0).any(axis=1) | (summary[list(RATES)] > 1).any(axis=1)]
    if len(bad):
        raise SummaryError(f"{path}: rates outside [0, 1] in rows {list(bad.index)}")
    if summary["n_valid"].isna().any() or (summary["n_valid"] < 0).any():
        raise SummaryError(f"{path}: n_valid must be a count in every row")
    duplicated = summary.duplicated(["env", "model", "planner"])
    if duplicated.any():
        rows = summary.loc[duplicated, ["env", "model", "planner"]].values.tolist()
        raise SummaryError(f"{path}: more than one row for {rows}")
    return summary


def write(summary: pd.DataFrame, path: str | Path) -> None:
    """CSV with an empty cell where a rate is undefined."""
    from vlmplan.records import write_atomic

    write_atomic(Path(path), summary.to_csv(index=False, float_format="%.10g"))
