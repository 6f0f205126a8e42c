"""Per-rule violation counts from trial records."""

from __future__ import annotations

from analysis.violations import most_broken, rule_violations


def record(model, planner, queries, valid=True):
    return {
        "env": "cube_easy",
        "model": model,
        "planner": planner,
        "model_label": model,
        "planner_label": {"cl_short": "CL-S", "ol": "OL"}[planner],
        "valid": valid,
        "queries": [
            {"violations": None if q is None else len(q), "violated_rules": q or []}
            for q in queries
        ],
    }


def test_rule_violations_count_plans_and_final_plans():
    records = [
        # three plans: the first two break A, the second also B, the last (final) is clean
        record("m", "cl_short", [["A"], ["A", "B"], []]),
        # a generation failure (None) does not count as a plan; the final plan breaks B
        record("m", "cl_short", [["B"], None]),
        record("m", "cl_short", [["A", "B", "C"]], valid=False),  # invalid: left out
        record("n", "ol", [["C"]]),
    ]
    table = rule_violations(records)
    rows = {(r.model, r.planner, r.rule): r for r in table.itertuples()}
    a = rows["m", "CL-S", "A"]
    assert (a.plans_violating, a.plans, a.trials_final_violating, a.trials) == (2, 4, 0, 2)
    b = rows["m", "CL-S", "B"]
    assert (b.plans_violating, b.share_of_plans, b.trials_final_violating) == (2, 0.5, 1)
    assert ("m", "CL-S", "C") not in rows
    assert rows["n", "OL", "C"].share_of_trials == 1.0

    top = most_broken(table, top=1)
    assert top[["model", "rule"]].values.tolist() == [["m", "A"], ["n", "C"]]
    assert rule_violations([]).empty and most_broken(rule_violations([])).empty
