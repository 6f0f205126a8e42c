"""The rule engine: each task satisfiable, each rule kind violable on its own."""

from __future__ import annotations

import pytest

from vlmplan.tasks import get_task
from vlmplan.tasks.rules import (
    Adjacent,
    AllBefore,
    Before,
    In,
    LogicalSequence,
    NotAdjacent,
    NotFirst,
    NotLast,
    PlaceEvent,
    PlaceOnce,
    RightAfter,
    violated_rules,
)

# Orders found by hand from tasks.md and checked against the rules below.
SATISFYING = {
    "cube_easy": [
        ("cyan_box", "basket"),
        ("green_box", "basket"),
        ("red_box", "basket"),
        ("black_box", "basket"),
        ("grey_box", "basket"),
        ("brown_box", "basket"),
        ("blue_box", "basket"),
    ],
    "ycb_easy": [
        ("lemon", "basket"),
        ("rubiks_cube", "basket"),
        ("orange", "basket"),
        ("tomato_soup_can", "basket"),
        ("tuna_fish_can", "basket"),
        ("baseball", "basket"),
        ("master_chef_can", "basket"),
    ],
    "ycb_medium": [
        ("lemon", "plate"),
        ("rubiks_cube", "basket"),
        ("orange", "plate"),
        ("tomato_soup_can", "basket"),
        ("tuna_fish_can", "basket"),
        ("baseball", "basket"),
        ("softball", "basket"),
        ("master_chef_can", "basket"),
    ],
    "ycb_hard": [
        ("tomato_soup_can", "basket"),
        ("lemon", "basket"),
        ("pear", "plate"),
        ("strawberry", "plate"),
        ("apple", "plate"),
        ("banana", "plate"),
        ("peach", "plate"),
    ],
}


def seq(events, objects):
    return LogicalSequence.from_events([PlaceEvent(o, r) for o, r in events], objects)


@pytest.mark.parametrize("task_id", sorted(SATISFYING))
def test_every_task_is_satisfiable(task_id):
    task = get_task(task_id)
    assert sorted(o for o, _ in SATISFYING[task_id]) == sorted(task.object_names)
    assert violated_rules(task.rules, seq(SATISFYING[task_id], task.object_names)) == []


@pytest.mark.parametrize("task_id", sorted(SATISFYING))
def test_empty_sequence_violates_only_presence_rules(task_id):
    task = get_task(task_id)
    broken = violated_rules(task.rules, seq([], task.object_names))
    assert all(isinstance(r, (Adjacent, RightAfter, In)) for r in broken)


OBJS = ("a", "b", "c", "d")


@pytest.mark.parametrize(
    ("rule", "events"),
    [
        (Before("a", "b"), [("b", "basket"), ("a", "basket"), ("c", "basket"), ("d", "basket")]),
        (Adjacent("a", "b"), [("a", "basket"), ("c", "basket"), ("b", "basket"), ("d", "basket")]),
        (
            RightAfter("b", "a"),
            [("b", "basket"), ("a", "basket"), ("c", "basket"), ("d", "basket")],
        ),
        (
            NotAdjacent("a", "b"),
            [("c", "basket"), ("a", "basket"), ("b", "basket"), ("d", "basket")],
        ),
        (NotFirst("a"), [("a", "basket"), ("b", "basket"), ("c", "basket"), ("d", "basket")]),
        (NotLast("d"), [("a", "basket"), ("b", "basket"), ("c", "basket"), ("d", "basket")]),
        (In("a", "plate"), [("a", "basket"), ("b", "plate"), ("c", "plate"), ("d", "plate")]),
        (
            AllBefore("basket", "plate"),
            [("a", "basket"), ("b", "plate"), ("c", "basket"), ("d", "plate")],
        ),
        (
            PlaceOnce(),
            [("a", None), ("a", "basket"), ("b", "basket"), ("c", "plate"), ("d", "plate")],
        ),
    ],
)
def test_each_rule_kind_can_be_violated_alone(rule, events):
    """The sequence violates the rule under test and satisfies a companion set of rules."""
    s = seq(events, OBJS)
    assert rule.violated(s)
    # The same sequence read by every other rule kind that it was built to satisfy:
    others = [r for r in _companions(events) if type(r) is not type(rule)]
    assert [r for r in others if r.violated(s)] == []


def _companions(events):
    """Rules of every kind that the event list satisfies, derived from its own order."""
    order = [o for o, r in events if r is not None]
    order = list(dict.fromkeys(order))
    final = {o: r for o, r in events}
    rules = [
        Before(order[0], order[-1]),
        Adjacent(order[0], order[1]),
        RightAfter(order[1], order[0]),
        NotAdjacent(order[0], order[-1]),
        NotFirst(order[-1]),
        NotLast(order[0]),
        In(order[-1], final[order[-1]]),
    ]
    if all(r == "basket" for _, r in events if r):
        rules.append(AllBefore("basket", "plate"))
    if len({o for o, _ in events}) == len(events):
        rules.append(PlaceOnce())
    return rules


def test_rule_semantics_on_partial_sequences():
    s = seq([("a", "basket")], OBJS)
    assert not Before("b", "c").violated(s)  # neither placed
    assert not Before("a", "b").violated(s)  # A placed, B not yet
    assert Before("b", "a").violated(s)  # B placed without A first
    assert Adjacent("a", "b").violated(s)  # needs both
    assert not NotAdjacent("a", "b").violated(s)
    assert not NotLast("a").violated(s)  # judged only on a sequence that places everything
    assert In("b", "basket").violated(s)  # not placed


def test_logical_sequence_uses_first_placement_and_last_receptacle():
    s = seq([("a", "basket"), ("b", "plate"), ("a", "plate")], OBJS)
    assert s.order == ("a", "b")
    assert s.final["a"] == "plate"
    # A placement outside any receptacle does not enter the order.
    s = seq([("a", None), ("b", "basket")], OBJS)
    assert s.order == ("b",)
    assert s.final["a"] is None


def _orders(names, length):
    import itertools

    return itertools.permutations(names, length)


@pytest.mark.parametrize("task_id", list(SATISFYING))
def test_a_prefix_some_completion_satisfies_is_never_pruned(task_id):
    """``can_still_hold`` is sound: of every prefix of every order (objects into their
    receptacles as SATISFYING has them), one that extends to an order satisfying a rule is
    kept; and the pruning rules do prune (each answers False somewhere)."""
    task = get_task(task_id)
    target = dict(SATISFYING[task_id])
    names = list(target)[:6]  # 6! orders: every prefix of them, for each rule
    others = [n for n in task.object_names if n not in names]
    rules = [r for r in task.rules if not set(getattr(r, "__dict__", {}).values()) & set(others)]

    def seq(order):
        return LogicalSequence.from_events([PlaceEvent(o, target[o]) for o in order], names)

    for rule in rules:
        holds = {order for order in _orders(names, len(names)) if not rule.violated(seq(order))}
        extendable = {order[:i] for order in holds for i in range(len(order) + 1)}
        pruned = 0
        for length in range(len(names) + 1):
            for prefix in _orders(names, length):
                keep = rule.can_still_hold(seq(prefix))
                assert keep or prefix not in extendable, (rule, prefix)
                pruned += not keep
        if isinstance(rule, (Before, Adjacent, RightAfter, NotAdjacent, NotFirst)):
            assert pruned, rule


def test_monotone_rules_prune_exactly_where_broken_and_presence_rules_never():
    seq = LogicalSequence.from_events([PlaceEvent("a", "basket"), PlaceEvent("b", "basket")], "abc")
    assert not Before("b", "a").can_still_hold(seq) and Before("a", "b").can_still_hold(seq)
    assert not NotAdjacent("a", "b").can_still_hold(seq) and not NotFirst("a").can_still_hold(seq)
    assert Adjacent("b", "c").can_still_hold(seq) and not Adjacent("a", "c").can_still_hold(seq)
    assert RightAfter("c", "b").can_still_hold(seq) and not RightAfter("c", "a").can_still_hold(seq)
    assert In("c", "plate").can_still_hold(seq) and NotLast("b").can_still_hold(seq)
    assert In("c", "plate").violated(seq)  # violated so far, yet a later place can satisfy it
