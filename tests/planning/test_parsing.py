from __future__ import annotations

import contextlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlmplan.parsing import Action, PlanParseError, parse_plan, render_plan

PICK = "pick(['red_box'], {})"
PLACE = "place(['red_box'], {'x': 0.51, 'y': 0.02, 'theta': 0.0})"


def test_canonical_form():
    a = Action("place", ("red_box",), {"x": 0.51, "y": 0.02, "theta": 0.0})
    assert str(a) == PLACE
    assert str(Action("pick", ("red_box",), {})) == PICK


@pytest.mark.parametrize(
    "text",
    [
        "{\"Reasoning\": \"r\", \"Full Plan\": [\"pick(['red_box'], {})\", \"place(['red_box'], {'x': 0.51, 'y': 0.02, 'theta': 0.00})\"]}",
        "```json\n{\"Reasoning\": \"r\", \"Full Plan\": [\"pick(['red_box'], {})\", \"place(['red_box'], {'x': 0.51, 'y': 0.02, 'theta': 0})\"]}\n```",
        "Sure! Here is my plan:\n{\"Reasoning\": \"r\", \"Full Plan\": [\"pick(['red_box'], {})\", \"place(['red_box'], {'x': 0.51, 'y': 0.02, 'theta': 0})\"]}\nGood luck.",
        "{'Reasoning': 'r', 'Full Plan': ['pick([\"red_box\"], {})', 'place([\"red_box\"], {\"x\": 0.51, \"y\": 0.02, \"theta\": 0})']}",
        "{\"Reasoning\": \"r\", \"Full Plan\": [ \"pick( [ 'red_box' ] , { } )\" , \"place(['red_box'],{'x':0.51,'y':0.02,'theta':0.0})\", ]}",
        "{\"Reasoning\": \"r\", \"Full Plan\": [\"pick(['red_box'], {})\", \"place(['red_box'], {'x': '0.51', 'y': '0.02', 'theta': '0'})\"]}",
    ],
)
def test_tolerates_what_models_send(text):
    assert parse_plan(text) == [
        Action("pick", ("red_box",), {}),
        Action("place", ("red_box",), {"x": 0.51, "y": 0.02, "theta": 0.0}),
    ]


@pytest.mark.parametrize(
    "text",
    [
        "",
        "I cannot help with that.",
        '{"Reasoning": "r"}',
        '{"Full Plan": "pick red box"}',
        "{\"Full Plan\": [\"__import__('os').system('echo hi')\"]}",
        '{"Full Plan": ["pick(red_box)"]}',
        "{\"Full Plan\": [\"place(['a'], {'x': nan})\"]}",
        "{\"Full Plan\": [\"place(['a'], {'x': 1e309})\"]}",
        "{\"Full Plan\": [\"place(['a'], {'x': os.system(1)})\"]}",
    ],
)
def test_rejects_non_plans(text):
    with pytest.raises(PlanParseError):
        parse_plan(text)


def test_never_runs_model_text(tmp_path):
    marker = tmp_path / "pwned"
    text = f'{{"Full Plan": ["pick([open({str(marker)!r}, \'w\')], {{}})"]}}'
    with pytest.raises(PlanParseError):
        parse_plan(text)
    assert not marker.exists()


names = st.from_regex(r"[a-z][a-z0-9_]{0,20}", fullmatch=True)
numbers = st.floats(min_value=-10, max_value=10, allow_nan=False, allow_infinity=False)
actions = st.one_of(
    st.builds(lambda o: Action("pick", (o,), {}), names),
    st.builds(
        lambda o, x, y, t: Action("place", (o,), {"x": x, "y": y, "theta": t}),
        names,
        numbers,
        numbers,
        numbers,
    ),
)


@given(st.lists(actions, max_size=30), st.text(max_size=200))
@settings(max_examples=300, deadline=None)
def test_round_trip(plan, reasoning):
    assert parse_plan(render_plan(plan, reasoning)) == plan


@given(st.text(max_size=2000))
@settings(max_examples=500, deadline=None)
def test_any_string_gives_actions_or_plan_parse_error(text):
    try:
        result = parse_plan(text)
    except PlanParseError:
        return
    assert isinstance(result, list) and all(isinstance(a, Action) for a in result)


@given(
    st.lists(
        st.sampled_from(
            ["{", "}", "[", "]", '"', "'", "Full Plan", ":", ",", "pick(", ")", "\\", "x"]
        ),
        max_size=300,
    )
)
@settings(max_examples=300, deadline=None)
def test_bracket_soup(parts):
    with contextlib.suppress(PlanParseError):
        parse_plan("".join(parts))
