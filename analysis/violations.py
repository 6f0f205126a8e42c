"""Which atomic rules each model breaks, from the ``trial.json`` of every trial run.

Two views per rule, over valid trials: how many of the parsed plans violate it (each planning
iteration judges the executed prefix followed by the new plan), and in how many trials the last
parsed plan still violates it.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import pandas as pd


def trial_records(
    tracking_uri: str | None = None,
    experiment: str = "vlmplan",
    scenarios: Iterable[str] | None = None,
) -> Iterator[dict[str, Any]]:
    """What :func:`rule_violations` reads of each trial record (read as a ``TrialRecord``),
    with the scenario's labels as ``model_label`` and ``planner_label``: of each scenario's
    latest finished trial run per initial condition, as the summary counts them; optionally
    only those of the given scenario keys (a summary's ``scenario`` column)."""
    from vlmplan import store

    uri = store.resolve_uri(explicit=tracking_uri)
    if not store.store_exists(uri):
        return
    client, experiment_id = store.open_experiment(uri, experiment)
    if experiment_id is None:
        return
    runs = [
        run
        for trial_runs in store.finished_trial_runs(client, experiment_id, scenarios).values()
        for run in store.latest_by_trial(trial_runs).values()
    ]
    for run, record in store.trial_records(client, runs):
        yield {
            "env": record.env,
            "model": record.model,
            "planner": record.planner,
            "model_label": run.data.tags.get(store.MODEL_LABEL, record.model),
            "planner_label": run.data.tags.get(store.PLANNER_LABEL, record.planner),
            "valid": record.valid,
            "queries": [
                {"violations": q.violations, "violated_rules": list(q.violated_rules)}
                for q in record.queries
            ],
        }


def rule_violations(records: Iterable[dict[str, Any]]) -> pd.DataFrame:
    """One row per env, model, planner and rule: plans and trials violating it."""
    counts: dict[tuple[str, str, str, str], list[int]] = {}
    totals: dict[tuple[str, str, str], list[int]] = {}
    for record in records:
        if not record["valid"]:
            continue
        key = (
            record["env"],
            record.get("model_label", record["model"]),
            record.get("planner_label", record["planner"]),
        )
        plans = [q for q in record["queries"] if q["violations"] is not None]
        total = totals.setdefault(key, [0, 0])
        total[0] += len(plans)
        total[1] += 1
        for q in plans:
            for rule in q["violated_rules"]:
                counts.setdefault((*key, rule), [0, 0])[0] += 1
        if plans:
            for rule in plans[-1]["violated_rules"]:
                counts.setdefault((*key, rule), [0, 0])[1] += 1
    rows = []
    for (env, model, planner, rule), (in_plans, in_final) in counts.items():
        n_plans, n_trials = totals[env, model, planner]
        rows.append(
            {
                "env": env,
                "model": model,
                "planner": planner,
                "rule": rule,
                "plans_violating": in_plans,
                "plans": n_plans,
                "share_of_plans": in_plans / n_plans if n_plans else float("nan"),
                "trials_final_violating": in_final,
                "trials": n_trials,
                "share_of_trials": in_final / n_trials,
            }
        )
    columns = [
        "env", "model", "planner", "rule", "plans_violating", "plans", "share_of_plans",
        "trials_final_violating", "trials", "share_of_trials",
    ]  # fmt: skip
    frame = pd.DataFrame(rows, columns=columns)
    return frame.sort_values(
        ["env", "model", "planner", "plans_violating"], ascending=[True, True, True, False]
    ).reset_index(drop=True)


def most_broken(violations: pd.DataFrame, top: int = 5) -> pd.DataFrame:
    """Per model, the rules broken most often across all its plans (every env and planner)."""
    if violations.empty:
        return violations
    grouped = violations.groupby(["model", "env", "rule"], as_index=False)[
        ["plans_violating", "plans"]
    ].sum()
    grouped["share_of_plans"] = grouped["plans_violating"] / grouped["plans"]
    grouped = grouped.sort_values(
        ["model", "plans_violating", "rule"], ascending=[True, False, True]
    )  # ties by rule name, so the order never depends on the sort
    return grouped.groupby("model").head(top).reset_index(drop=True)
