"""What the notebooks share: the summary they read (``VLMPLAN_SUMMARY``, else one made from the
default MLflow store) and the store the trial records come from."""

from __future__ import annotations

import logging
import os

import pandas as pd

from analysis import summary as summary_mod

log = logging.getLogger(__name__)


def load_summary() -> pd.DataFrame:
    """The summary named by ``VLMPLAN_SUMMARY``, or else one made from the default store
    (``MLFLOW_TRACKING_URI``, else ``./mlflow.db``; experiment ``VLMPLAN_EXPERIMENT`` or
    ``vlmplan``)."""
    path = os.environ.get("VLMPLAN_SUMMARY")
    if path:
        log.info("summary: %s", path)
        return summary_mod.read(path)
    uri, experiment = summary_mod.default_tracking_uri(), experiment_name()
    log.info("summary: made from %s, experiment %r", uri, experiment)
    return summary_mod.from_mlflow(uri, experiment)


def experiment_name() -> str:
    return os.environ.get("VLMPLAN_EXPERIMENT", "vlmplan")
