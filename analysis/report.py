"""``report``: every table, figure and observation of the study from one summary."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from analysis.figures import write_figures
from analysis.observations import observations
from analysis.sentences import markdown
from analysis.tables import write_tables


def to_json(found: list[dict]) -> str:
    return json.dumps(found, indent=2, allow_nan=False) + "\n"


def write_report(
    summary: pd.DataFrame,
    out: Path,
    use_holm: bool = False,
    tracking_uri: str | None = None,
    experiment: str = "vlmplan",
    mlflow_ui: str = "http://127.0.0.1:5000",
) -> list[Path]:
    """Tables per environment (.tex, .md, .csv), three figures, observations.json/.md and
    index.html (all of it on one page); and, for a summary made from a store (``tracking_uri``,
    default the default store), the scene figure and the page's links to each scenario's run
    in the MLflow UI at ``mlflow_ui``."""
    from analysis.page import run_links, write_page
    from analysis.scenes import write_scene_figure
    from analysis.summary import default_tracking_uri
    from vlmplan.records import write_atomic

    out = Path(out)
    written = write_tables(summary, out)
    written += write_figures(summary, out)
    uri = tracking_uri or default_tracking_uri()
    written += write_scene_figure(summary, out, uri, experiment)
    found = observations(summary, use_holm)
    sentences = markdown(found)
    for name, text in (("observations.json", to_json(found)), ("observations.md", sentences)):
        write_atomic(out / name, text)
        written.append(out / name)
    links = run_links(summary, uri, experiment, mlflow_ui.rstrip("/"))
    written.append(write_page(summary, out, sentences, links))
    return written
