from __future__ import annotations

import base64
from pathlib import Path

import pytest

from vlmplan.parsing import Action
from vlmplan.planning import prompts
from vlmplan.render import Views

SHARED = Path(__file__).resolve().parents[3] / "shared" / "prompts"
NAMES = [
    "planner_open_loop",
    "planner_closed_loop",
    "planner_closed_loop_no_warm_start",
    "env_cube_easy",
    "env_ycb_easy",
    "env_ycb_medium",
    "env_ycb_hard",
]


@pytest.mark.skipif(
    not SHARED.is_dir(), reason="the study's shared/ folder is not beside this clone"
)
@pytest.mark.parametrize("name", NAMES)
def test_project_copy_is_verbatim(name):
    assert prompts.template(name) == (SHARED / f"{name}.txt").read_text(encoding="utf-8")


def test_fill_replaces_only_the_placeholders():
    desc = "DESC {with braces}"
    t = prompts.template(prompts.CLOSED_LOOP)
    filled = prompts.fill(prompts.CLOSED_LOOP, desc, 2, "1. x - not executed")
    assert filled == t.replace("{domain_desc}", desc).replace("{n_steps_replan}", "2").replace(
        "{prev_plan}", "1. x - not executed"
    )
    assert '"Full Plan": ["pick([\'apple\'], {})"' in filled  # the JSON example stays verbatim
    nws = prompts.fill(prompts.CLOSED_LOOP_NWS, desc)
    assert nws == prompts.template(prompts.CLOSED_LOOP_NWS).replace("{domain_desc}", desc)
    assert "previously generated" not in nws


def test_prev_plan_layout():
    plan = [
        Action("pick", ("a",), {}),
        Action("place", ("a",), {"x": 0.1, "y": 0.2, "theta": 0.0}),
        Action("pick", ("b",), {}),
    ]
    steps = prompts.plan_steps(
        plan, [(True, "picked a"), (False, "a would overlap b at (0.100, 0.200)")]
    )
    assert prompts.format_prev_plan(steps) == (
        "1. pick(['a'], {}) - executed: success\n"
        "2. place(['a'], {'x': 0.1, 'y': 0.2, 'theta': 0.0}) - executed: failed (a would overlap b at (0.100, 0.200))\n"
        "3. pick(['b'], {}) - not executed"
    )


def test_messages_carry_two_png_data_urls():
    views = Views(front=b"\x89PNGfront", top=b"\x89PNGtop")
    msgs = prompts.messages("hello", views)
    content = msgs[0]["content"]
    assert content[0] == {"type": "text", "text": "hello"}
    urls = [c["image_url"]["url"] for c in content[1:]]
    assert [base64.b64decode(u.split(",", 1)[1]) for u in urls] == [b"\x89PNGfront", b"\x89PNGtop"]
    assert all(u.startswith("data:image/png;base64,") for u in urls)
    assert prompts.messages("hello", None) == [{"role": "user", "content": "hello"}]
