"""``report``: every table, figure and observation of the study from one summary.

The report's files are written to a temporary folder inside ``--out`` first and moved into place
only when all are written, ``index.html`` last: a full disk (or any failed write) leaves the old
report as it was, with a :class:`ReportError` saying why. Nothing else in ``--out`` is touched
(``make report`` keeps its ``summary.csv`` there).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

import pandas as pd

from analysis.failures import write_failures
from analysis.figures import write_figures
from analysis.observations import observations
from analysis.sentences import markdown
from analysis.tables import write_tables

log = logging.getLogger(__name__)
PAGE = "index.html"


class ReportError(Exception):
    """The report could not be written: says where, why, and what stands."""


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
    in the MLflow UI at ``mlflow_ui``. Returns the files written, in ``out``."""
    from analysis.summary import default_tracking_uri

    out = Path(out)
    uri = tracking_uri or default_tracking_uri()
    try:
        out.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".report-", dir=out))
    except OSError as err:
        raise ReportError(f"could not write the report to {out}: {_why(err)}") from err
    try:
        try:
            names = _write_all(summary, staging, use_holm, uri, experiment, mlflow_ui)
        except OSError as err:
            raise ReportError(
                f"could not write the report to {out}: {_why(err)}; nothing was replaced, the "
                "report there is as it was"
            ) from err
        return _move_into_place(staging, out, names)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _write_all(
    summary: pd.DataFrame, out: Path, use_holm: bool, uri: str, experiment: str, ui: str
) -> list[str]:
    """Every file of the report, written into ``out``; their names, the page last."""
    from analysis.page import run_links, write_page
    from vlmplan.records import write_atomic

    written = write_tables(summary, out)
    written += write_figures(summary, out)
    notes: list[str] = []  # for the page's head
    readable = _store_readable(uri, experiment, notes)
    links: dict[str, str] = {}
    if readable:
        from analysis.paired_runs import write_paired_runs  # the paired views' trials (#28)

        written += write_failures(summary, out, uri, experiment)  # "Why trials fail" (#28)
        written += _scene_figure(summary, out, uri, experiment, notes)
        written += write_paired_runs(summary, out, uri, experiment, ui.rstrip("/"))
        links = run_links(summary, uri, experiment, ui.rstrip("/"))
    found = observations(summary, use_holm)
    sentences = markdown(found)
    for name, text in (("observations.json", to_json(found)), ("observations.md", sentences)):
        write_atomic(out / name, text)
        written.append(out / name)
    written.append(write_page(summary, out, sentences, links, notes))
    return [p.name for p in written]


def _store_readable(uri: str, experiment: str, notes: list[str]) -> bool:
    """Whether the parts read from the store can be made: a store that is not there has none
    (each part says so itself); one that fails or does not answer leaves them out, the rest of
    the report being the summary's alone, and the page and the log say why."""
    from vlmplan.store import from_store, open_experiment, store_exists, store_failure
    from vlmplan.uris import redact

    if not store_exists(uri):
        return True
    left_out = (
        "the parts read from it (why trials fail, the scene figure, the paired views, the "
        "links to the runs) are left out"
    )
    try:
        _, experiment_id = open_experiment(uri, experiment)
    except Exception as err:
        if not from_store(err):
            raise
        note = f"{store_failure(uri, err)}: {left_out}"
    else:
        if experiment_id is not None:
            return True
        note = f"no experiment {experiment!r} in the store at {redact(uri)}: {left_out}"
    log.warning("%s", note)
    notes.append(note)
    return False


def _scene_figure(
    summary: pd.DataFrame, out: Path, uri: str, experiment: str, notes: list[str]
) -> list[Path]:
    """The scene figure, or none when a stored view is not a readable PNG: the report goes on
    without it, and the page and the log name the artifact."""
    from analysis.scenes import SceneImageError, write_scene_figure

    try:
        return write_scene_figure(summary, out, uri, experiment)
    except SceneImageError as err:
        note = f"fig_scenes.png is left out: {err}"
        log.warning("%s", note)
        notes.append(note)
        return []


def _move_into_place(staging: Path, out: Path, names: list[str]) -> list[Path]:
    """Each written file into ``out`` (a rename within one file system), the page last."""
    order = [n for n in names if n != PAGE] + [n for n in names if n == PAGE]
    moved: list[Path] = []
    for name in order:
        try:
            os.replace(staging / name, out / name)
        except OSError as err:
            raise ReportError(
                f"could not move {name} into {out}: {_why(err)}; "
                f"{len(moved)} of {len(order)} files were replaced, {PAGE} is the old one"
            ) from err
        moved.append(out / name)
    return moved


def _why(err: OSError) -> str:
    return err.strerror or str(err) or type(err).__name__
