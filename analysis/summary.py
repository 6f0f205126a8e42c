"""The summary: one row per scenario (task environment x model x planner, by scenario key).

It is made from the MLflow store (each scenario's trial runs, merged by initial condition) or
read from a CSV, which may come from elsewhere: a published table has rates and ``n_valid`` but no
correction counts, and every function downstream accepts that.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import pandas as pd

from vlmplan.failures import FAILURE_CLASSES, FAILURE_COLUMNS
from vlmplan.metrics import count_columns as metric_counts
from vlmplan.metrics import metrics, scenario_metrics
from vlmplan.uris import redact

log = logging.getLogger(__name__)

PAIRING = ("first_plan_pairs", "first_plan_shared")  # trials paired with OL; sharing its plan
# The failure classes' counts of valid trials (vlmplan.failures) follow code_versions.
TRAILING = ("code_versions", *FAILURE_COLUMNS, "scenario", "scenario_run")
# The summary's columns follow the metric registry (vlmplan.metrics), read when they are used,
# so a metric registered after import (a plug-in's) is a column too:
# env, model, planner, the study's metrics, n_valid, n_invalid, their counts (cfp_n, pos,
# pos_possible, neg, neg_possible), every other metric (and its counts: usd_per_completed),
# PAIRING, the per-trial outcomes, TRAILING.


def rates() -> tuple[str, ...]:
    """The study's metrics: the tables' columns and the comparisons' metrics."""
    return tuple(m.name for m in metrics(study=True))


def count_columns() -> tuple[str, ...]:
    """The valid and invalid trials, then the sums the metrics keep (``Metric.counts``)."""
    return tuple(dict.fromkeys(("n_valid", "n_invalid", *metric_counts())))


def outcome_columns() -> tuple[str, ...]:
    """Per-trial outcomes for the paired test, of the study's metrics over trials: one
    character per initial condition, "1" success, "0" failure, "." not counted (invalid, or
    not run). Only a store-made summary has them."""
    return tuple(f"outcomes_{m.name}" for m in metrics(study=True) if m.over_trials)


def columns() -> tuple[str, ...]:
    """A store-made summary's columns, in order."""
    others = [c for m in metrics(study=False) for c in (m.name, *(m.counts or ())) if c]
    return tuple(
        dict.fromkeys(
            ("env", "model", "planner", *rates(), "n_valid", "n_invalid",
             *metric_counts(study=True), *others, *PAIRING, *outcome_columns(), *TRAILING)
        )
    )  # fmt: skip


def required() -> tuple[str, ...]:
    """What a summary from elsewhere must have."""
    return ("env", "model", "planner", *rates(), "n_valid")


def numeric_columns() -> tuple[str, ...]:
    """Every metric's and count's column (an empty cell: undefined)."""
    return (*(m.name for m in metrics()), *count_columns(), *PAIRING, *FAILURE_COLUMNS)


PLANNER_ORDER = ("OL", "CL-F", "CL-H", "CL-S", "CL-H-NWS", "CL-S-NWS")
ENV_ORDER = ("cube_easy", "ycb_easy", "ycb_medium", "ycb_hard")  # the paper's; others follow


def envs_in_order(envs: Iterable[str]) -> list[str]:
    """The task environments in the paper's order, any others after them by name."""
    known = set(envs)
    return [e for e in ENV_ORDER if e in known] + sorted(known - set(ENV_ORDER))


class SummaryError(ValueError):
    """A summary that cannot be analysed, with what is wrong in it."""


class StoreReadError(RuntimeError):
    """The store failed or did not answer while it was read: its URI and the error, with every
    password hidden (MLflow's own messages name the URI as given, credentials and all)."""


@contextlib.contextmanager
def reading(uri: str) -> Iterator[None]:
    """Turn what a failing store raises into :class:`StoreReadError` (no chained traceback
    that would show the password)."""
    from vlmplan.store import from_store, store_failure

    try:
        yield
    except StoreReadError:
        raise
    except Exception as err:
        if not from_store(err):
            raise
        raise StoreReadError(store_failure(uri, err)) from None


def default_tracking_uri() -> str:
    """As the pipeline writes: ``MLFLOW_TRACKING_URI``, else ``mlflow.db`` in this directory."""
    from vlmplan.store import resolve_uri

    return resolve_uri()


def open_store(tracking_uri: str | None, experiment: str) -> tuple[str, Any, str]:
    """(URI, client, experiment id) of a store that exists and holds the experiment; else
    :class:`SummaryError` saying what is missing (reading never creates a store)."""
    from vlmplan.store import open_experiment, resolve_uri, store_exists
    from vlmplan.uris import FILE_STORE_REFUSED, file_store

    uri = resolve_uri(explicit=tracking_uri)
    if file_store(uri):
        raise SummaryError(f"the store {redact(uri)} is {FILE_STORE_REFUSED}")
    if not store_exists(uri):
        raise SummaryError(
            f"no MLflow store at {redact(uri)} (run a sweep, or pass --tracking-uri)"
        )
    with reading(uri):
        client, experiment_id = open_experiment(uri, experiment)
    if experiment_id is None:
        raise SummaryError(f"no experiment {experiment!r} in {redact(uri)}")
    return uri, client, experiment_id


def from_mlflow(tracking_uri: str | None = None, experiment: str = "vlmplan") -> pd.DataFrame:
    """One row per scenario key of ``experiment``, its metrics computed over its finished trial
    runs: runs of one scenario are merged by trial (the latest record of each initial condition
    stands), different scenarios never are."""
    from vlmplan.store import finished_trial_runs, latest_by_trial

    uri, client, experiment_id = open_store(tracking_uri, experiment)
    with reading(uri):
        by_scenario = finished_trial_runs(client, experiment_id)
    latest = {key: latest_by_trial(trial_runs) for key, trial_runs in by_scenario.items()}
    open_loop = _open_loop_answers(latest)
    rows = [_row(key, runs, latest[key], open_loop) for key, runs in by_scenario.items()]
    if not rows:
        raise SummaryError(f"no finished trial run in experiment {experiment!r} of {redact(uri)}")
    _distinct_labels(rows)
    return order(pd.DataFrame(rows, columns=list(columns())))


def _row(
    key: str, trial_runs: list[Any], latest: dict[int, Any], open_loop: dict[str, dict[int, str]]
) -> dict[str, object]:
    """The summary row of one scenario: ``latest`` is its latest run per trial."""
    from vlmplan.store import CODE_VERSION, MODEL_LABEL, PAIR, PARENT, PLANNER_LABEL, run_order
    from vlmplan.store import from_mlflow as outcome_of

    newest = max(trial_runs, key=run_order)
    tags = newest.data.tags
    outcomes = [outcome_of(r) for r in latest.values()]
    values = scenario_metrics(outcomes).as_dict()
    row: dict[str, object] = {
        "env": newest.data.params["env"],
        "model": tags[MODEL_LABEL],
        "planner": tags[PLANNER_LABEL],
    }
    for name in (m.name for m in metrics()):
        row[name] = math.nan if values[name] is None else values[name]
    row.update({k: values.get(k) for k in count_columns()})
    row.update(_outcome_strings(outcomes))
    ol = open_loop.get(tags.get(PAIR, "")) if tags.get(PLANNER_LABEL) != "OL" else None
    row.update(_pairing(_first_answers(latest), ol))
    row["code_versions"] = " ".join(  # the code behind the row's trials (not in the key)
        sorted({r.data.tags.get(CODE_VERSION, "unknown") for r in latest.values()})
    )
    row.update(failure_counts(latest.values()))
    row.update({"scenario": key, "scenario_run": tags.get(PARENT, ""), "pair": tags.get(PAIR)})
    return row


def failure_counts(trial_runs: Iterable[Any]) -> dict[str, float]:
    """The :data:`FAILURE_COLUMNS` of one scenario: its valid trial runs per failure class;
    empty (NaN) where a valid run has no class (recorded before there were classes)."""
    from vlmplan.store import FAILURE, VALID

    classes = [r.data.tags.get(FAILURE, "") for r in trial_runs if r.data.tags.get(VALID) == "true"]
    if not all(classes):
        return dict.fromkeys(FAILURE_COLUMNS, math.nan)
    return {col: classes.count(c) for col, c in zip(FAILURE_COLUMNS, FAILURE_CLASSES, strict=True)}


def _first_answers(trials: dict[int, Any]) -> dict[int, str]:
    from vlmplan.store import FIRST_ANSWER

    return {i: r.data.tags.get(FIRST_ANSWER, "") for i, r in trials.items()}


def _open_loop_answers(latest: dict[str, dict[int, Any]]) -> dict[str, dict[int, str]]:
    """Pair key -> the OL scenario's first answer per trial."""
    from vlmplan.store import PAIR, PLANNER_LABEL

    return {
        r.data.tags[PAIR]: _first_answers(trials)
        for trials in latest.values()
        for r in list(trials.values())[:1]
        if r.data.tags.get(PLANNER_LABEL) == "OL" and r.data.tags.get(PAIR)
    }


def _pairing(mine: dict[int, str], ol: dict[int, str] | None) -> dict[str, float]:
    """The OL -> CL pairing: trials of both, and those sharing a first plan (none for OL)."""
    if ol is None:
        return dict.fromkeys(PAIRING, math.nan)
    both = [i for i in mine if i in ol]
    shared = sum(bool(mine[i]) and mine[i] == ol[i] for i in both)
    return {"first_plan_pairs": len(both), "first_plan_shared": shared}


def _outcome_strings(outcomes: list[Any]) -> dict[str, str]:
    """The :func:`outcome_columns` of one scenario from its trials (``TrialOutcome``s)."""
    size = max((o.trial for o in outcomes), default=-1) + 1
    out = {}
    for metric in metrics(study=True):
        if not metric.over_trials or metric.numerator is None:
            continue
        chars = ["."] * size
        for o in outcomes:
            if metric.over(o):
                chars[o.trial] = "1" if o.value(metric.numerator) else "0"
        out[f"outcomes_{metric.name}"] = "".join(chars)
    return out


def _distinct_labels(rows: list[dict[str, Any]]) -> None:
    """Scenarios whose labels coincide differ in a setting the labels do not show (a protocol
    setting such as ``render.width`` or ``motion.release_checks``): each such task-and-model
    group keeps its own rows, its model label followed by its pair key's first digits (the same
    for all of its planners, so they are still compared with each other), with a warning."""
    groups: dict[tuple[Any, Any], set[str]] = {}
    for row in rows:
        groups.setdefault((row["env"], row["model"]), set()).add(row["pair"])
    for (env, model), pairs in groups.items():
        if len(pairs) > 1:
            log.warning(
                "%s/%s: %d scenario groups share these labels (they differ in a protocol "
                "setting); shown as %s",
                env,
                model,
                len(pairs),
                ", ".join(f"{model}#{p[:6]}" for p in sorted(pairs)),
            )
    for row in rows:
        if len(groups[row["env"], row["model"]]) > 1:
            row["model"] = f"{row['model']}#{row['pair'][:6]}"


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
    """A summary CSV: ours, or an external one with at least the :func:`required` columns."""
    numeric = numeric_columns()
    try:
        summary = pd.read_csv(
            path,
            dtype={
                "env": str,
                "model": str,
                "planner": str,
                **dict.fromkeys(outcome_columns(), str),
            },
            keep_default_na=False,
            na_values={c: [""] for c in numeric},
        )
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        raise SummaryError(f"cannot read the summary {path}: {err}") from err
    missing = [c for c in required() if c not in summary.columns]
    if missing:
        raise SummaryError(f"{path}: missing columns {missing}; a summary needs {list(required())}")
    _check(summary, path)
    for column in numeric:
        if column in summary.columns:
            summary[column] = pd.to_numeric(summary[column])
    # An external summary may leave out the invalid trials (then none) and CFP's denominator
    # (then every trial: the study divides CFP by all of them).
    if "n_invalid" not in summary.columns:
        summary["n_invalid"] = 0
    summary["n_invalid"] = summary["n_invalid"].fillna(0)
    if "cfp_n" not in summary.columns:
        summary["cfp_n"] = summary["n_valid"] + summary["n_invalid"]
    summary["cfp_n"] = summary["cfp_n"].fillna(summary["n_valid"] + summary["n_invalid"])
    duplicated = summary.duplicated(["env", "model", "planner"])
    if duplicated.any():
        rows = summary.loc[duplicated, ["env", "model", "planner"]].values.tolist()
        raise SummaryError(f"{path}: more than one row for {rows}")
    return summary


def _check(summary: pd.DataFrame, path: str | Path) -> None:
    """Every value a summary from elsewhere may get wrong, named by row (the CSV's line) and
    column: one line, never a traceback, never a silent gap."""

    def fail(i: int, column: str, value: Any, expected: str) -> None:
        raise SummaryError(f"{path}, line {i + 2}, column {column}: {value!r} is not {expected}")

    present = [m for m in metrics() if m.name in summary.columns]
    bounded = [(m.counts[0], m.counts[1]) for m in present if m.counts and m.counts[0]]
    for i, row in summary.iterrows():
        assert isinstance(i, int)
        for column in ("env", "model", "planner"):
            if not isinstance(row[column], str) or not row[column].strip():
                fail(i, column, row[column], "a non-empty name")
        for metric in present:
            value = row[metric.name]
            if _blank(value):
                continue
            number = _number(value)
            if metric.proportion and (number is None or not 0.0 <= number <= 1.0):
                fail(i, metric.name, value, "a rate in [0, 1] (or empty where undefined)")
            if number is None:
                fail(i, metric.name, value, "a number (or empty where undefined)")
        for column in (*count_columns(), *PAIRING, *FAILURE_COLUMNS):
            if column not in summary.columns or (_blank(row[column]) and column != "n_valid"):
                continue
            number = _number(row[column])
            if number is None or number < 0 or number != int(number):
                fail(i, column, row[column], "a count (a whole number, 0 or more)")
        for num, den in bounded:
            if num in summary.columns and den in summary.columns:
                a, b = _number(row[num]), _number(row[den])
                if a is not None and b is not None and a > b:
                    fail(i, num, row[num], f"at most {den} ({row[den]!r})")


def _blank(value: Any) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value)) or value == ""


def _number(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def write(summary: pd.DataFrame, path: str | Path) -> None:
    """CSV with an empty cell where a rate is undefined."""
    from vlmplan.records import write_atomic

    write_atomic(Path(path), summary.to_csv(index=False, float_format="%.10g"))
