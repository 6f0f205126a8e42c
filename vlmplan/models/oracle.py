"""Scripted planners: the privileged oracle and its seeded, noisy variant (synthetic, not a
language model). Both answer in the JSON text a language model would, so the parser and the
whole loop run for real."""

from __future__ import annotations

import hashlib
import random
import threading
import time
from collections.abc import Sequence
from typing import Any

import vlmplan
from vlmplan.models.base import ModelBase, PlanningContext, Query, Reply
from vlmplan.models.cache import Memo, ResponseCache
from vlmplan.models.oracle_search import OracleSearch
from vlmplan.parsing import Action, render_plan
from vlmplan.provenance import code_version
from vlmplan.tasks.rules import PlaceEvent


class OracleModel(ModelBase):
    """Reads the task's rules and the scene (never the prompt), searches for an order that
    satisfies every rule and placements the motion planner accepts, and answers with the plan."""

    takes_images = False
    queries_free = True  # scripted

    def __init__(self, **common: Any) -> None:
        """The fields of :class:`~vlmplan.models.configs.OracleConfig`: only the common ones."""
        super().__init__(**common)
        # A plan is a function of the state and of this code (hence the commit in the key).
        self.plans: Memo[tuple[Action, ...]] = Memo(
            f"oracle/{code_version()}/{vlmplan.__version__}/",
            "oracle",
            encode=lambda plan: {"plan": [str(a) for a in plan]},
            decode=lambda stored: tuple(_action(a) for a in stored["plan"]),
        )
        self._local = threading.local()  # each trial thread plans on its own scratch scene

    def check_ready(self) -> None:
        return None

    def keep_plans_in(self, store: ResponseCache) -> None:
        """Searched plans persist in the response cache, shared by a sweep's processes: the six
        planners of a scenario start from the same states. This memoizes the search, plans
        through states no query has reached yet included, and the reply to a known state says
        so: not what a response cache in front of the oracle could do."""
        self.plans.keep_in(store)

    def describe(self) -> dict[str, str]:
        return {"model_string": f"vlmplan/{self.id}", "endpoint": "local (scripted)"}

    def plan(self, query: Query) -> tuple[list[Action], str]:
        ctx = query.context
        key = _state_key(ctx.task.id, ctx.state.state_bytes(), ctx.executed)
        known = self.plans.get(key)
        if known is not None:  # a state the oracle has planned from or through already
            return list(known), "the rest of a plan already found from this state"
        searches = self._local.__dict__.setdefault("searches", {})
        search = searches.get(ctx.task.id)
        if search is None:
            search = searches[ctx.task.id] = OracleSearch(ctx.task, ctx.sandbox(ctx.task))
        found = search.plan(ctx.state, ctx.executed)
        # The states the simulated plan passed through get the rest of it (a state found
        # before keeps its plan); only a plan that completes the task is shared.
        entries = [(key, tuple(found.actions), True)] + [
            (_state_key(ctx.task.id, state, events), tuple(found.actions[i:]), False)
            for state, events, i in found.checkpoints
        ]
        self.plans.put_all(entries, persist=found.complete)
        reasoning = "Oracle: an order that satisfies every rule, with placements checked by the motion planner."
        if found.note:
            reasoning += " " + found.note
        return found.actions, reasoning

    def complete(self, query: Query) -> Reply:
        start = time.perf_counter()
        actions, reasoning = self.plan(query)
        return Reply(render_plan(actions, reasoning), latency_s=time.perf_counter() - start)


def _action(text: str) -> Action:
    import json

    from vlmplan.parsing import parse_plan

    return parse_plan(json.dumps({"Full Plan": [text]}))[0]


def _state_key(task_id: str, state: bytes, events: Sequence[PlaceEvent]) -> bytes:
    return hashlib.sha256(
        task_id.encode() + state + repr([(e.obj, e.receptacle) for e in events]).encode()
    ).digest()


class NoisyOracleModel(OracleModel):
    """The oracle with seeded mistakes, documented as synthetic: order swaps, placement jitter,
    occasional malformed output, and anchoring on its previous plan. The noise stream is seeded
    by (seed, task, trial, query), so a trial's mistakes do not depend on what ran before."""

    takes_images = True

    def __init__(
        self,
        *,
        seed: int,
        swap_prob: float,
        jitter: float,
        malformed_prob: float,
        anchor_prob: float,
        **common: Any,
    ) -> None:
        """The fields of :class:`~vlmplan.models.configs.NoisyOracleConfig`."""
        super().__init__(**common)
        self.seed = int(seed)
        self.swap_prob = float(swap_prob)
        self.jitter = float(jitter)
        self.malformed_prob = float(malformed_prob)
        self.anchor_prob = float(anchor_prob)

    def describe(self) -> dict[str, str]:
        return {
            "model_string": f"vlmplan/{self.id}(seed={self.seed})",
            "endpoint": "local (scripted)",
        }

    def complete(self, query: Query) -> Reply:
        start = time.perf_counter()
        ctx = query.context
        rng = random.Random(f"{self.seed}/{ctx.task.id}/{ctx.trial}/{ctx.query_index}")
        if rng.random() < self.malformed_prob:
            text = '{"Reasoning": "I will pick the objects one by one", "Full Plan": [pick(red), place(red, 0.1, 0.2)'
            return Reply(text, latency_s=time.perf_counter() - start)
        noise = []
        if ctx.previous_plan and rng.random() < self.anchor_prob:
            actions = list(ctx.previous_plan)[_executed_count(ctx) :]
            noise.append("anchored on the previous plan")
        else:
            actions, _ = self.plan(query)
            actions = list(actions)
        if rng.random() < self.swap_prob:
            actions = _swap_two_objects(actions, rng)
            noise.append("swapped two objects")
        out = []
        for a in actions:
            if a.name == "place" and rng.random() < self.jitter:
                p = dict(a.params)
                p["x"] = round(p["x"] + rng.uniform(-0.08, 0.08), 3)
                p["y"] = round(p["y"] + rng.uniform(-0.08, 0.08), 3)
                a = Action(a.name, a.objects, p)
                noise.append(f"jittered {a.objects[0]}")
            out.append(a)
        text = render_plan(
            out,
            "Noisy oracle (synthetic): " + ("; ".join(noise) if noise else "no mistakes this time"),
        )
        return Reply(text, latency_s=time.perf_counter() - start)


def _executed_count(ctx: PlanningContext) -> int:
    """How many actions of the previous plan succeeded (a failed one is repeated)."""
    return sum(ok for ok, _ in ctx.previous_outcomes)


def _swap_two_objects(actions: list[Action], rng: random.Random) -> list[Action]:
    """Exchange the positions of two objects' pick-place pairs in the plan."""
    pairs: list[list[Action]] = []
    for a in actions:
        if a.name == "pick" or not pairs:
            pairs.append([a])
        else:
            pairs[-1].append(a)
    if len(pairs) < 2:
        return actions
    i, j = rng.sample(range(len(pairs)), 2)
    pairs[i], pairs[j] = pairs[j], pairs[i]
    return [a for pair in pairs for a in pair]
