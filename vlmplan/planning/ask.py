"""One query of the planning loop: the prompt filled on the current state, the views, the
model's reply (the first one paired across planners), the parsed plan and its record."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from vlmplan.models.base import PlannerModel, PlanningContext, Query, Reply
from vlmplan.motion.executor import MotionExecutor
from vlmplan.motion.sandbox import MotionSandbox
from vlmplan.parsing import MAX_ACTIONS, Action, PlanParseError, parse_plan
from vlmplan.planner_spec import PlannerSpec
from vlmplan.planners import Planner
from vlmplan.planning import prompts
from vlmplan.planning.pairing import FirstAnswers, answer_key
from vlmplan.records import ActionRecord, QueryRecord
from vlmplan.render import Views
from vlmplan.scenario import Scenario
from vlmplan.tasks.rules import PlaceEvent, violation_flags
from vlmplan.tasks.scene import Scene
from vlmplan.tasks.state_text import domain_description, state_text

# Finish reasons that mean the text is the model's whole answer; "length" means it was cut.
ANSWERED = ("stop", "tool_calls", "function_call", "eos", "end_turn")


@dataclass
class Trace:
    """What a trial gathers as it runs: its queries, actions, placements and images."""

    queries: list[QueryRecord] = field(default_factory=list)
    actions: list[ActionRecord] = field(default_factory=list)
    events: list[PlaceEvent] = field(default_factory=list)
    iterations: list[list[bool]] = field(default_factory=list)
    images: dict[str, bytes] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    frames: list = field(default_factory=list)
    generation_failures: int = 0
    model_s: float = 0.0
    render_s: float = 0.0
    first_plan_from: str = "fresh"
    pixels: dict = field(default_factory=dict)  # front views as arrays, for the storyboard
    plan: list[Action] = field(default_factory=list)  # the last plan that parsed
    outcomes: list[tuple[bool, str]] = field(default_factory=list)  # what became of its actions


@dataclass(frozen=True)
class Pairing:
    """Where a trial's first answer is shared: the process's first-answer store and the
    scenario whose pair key and label it files the answer under."""

    answers: FirstAnswers
    scenario: Scenario


def planned_events(scene: Scene, actions: list[Action]) -> list[PlaceEvent]:
    """How a plan's places read logically: into the receptacle that contains the target."""
    return [
        PlaceEvent(a.objects[0], scene.logical_receptacle_of_point((a.params["x"], a.params["y"])))
        for a in actions
        if a.name == "place" and len(a.objects) == 1 and "x" in a.params and "y" in a.params
    ]


class Asker:
    """The query step of a trial: fills the planner's prompt on the current scene, renders
    the views for a model that takes images, gets the reply (a first one from the pairing),
    parses the plan and records the query. It holds its parts; the runner holds it."""

    def __init__(
        self,
        scene: Scene,
        executor: MotionExecutor,
        model: PlannerModel,
        planner: Planner,
        spec: PlannerSpec,
        draw: Callable[[Any], Views],
        max_plan_actions: int,
        pairing: Pairing | None = None,
    ) -> None:
        self.scene, self.executor, self.model = scene, executor, model
        self.planner, self.spec, self.draw = planner, spec, draw  # draw(data): the two views
        self.max_plan_actions = max_plan_actions
        self.pairing = pairing  # None: every trial asks its first query itself

    def ask(
        self,
        trace: Trace,
        trial: int,
        previous: list[Action],
        outcomes: list[tuple[bool, str]],
        deadline: float | None,
    ) -> list[Action] | None:
        """One query: the plan parsed from the reply, or None (a generation failure)."""
        index = len(trace.queries)
        template = self.planner.template(index)
        state = state_text(self.scene)
        desc = domain_description(self.scene)
        prompt = prompts.prompt(template, desc, self.spec.horizon, previous, outcomes)
        views, render_s = self._views(trace)
        context = PlanningContext(
            self.scene.task,
            self.executor.state(),
            MotionSandbox,
            tuple(trace.events),
            tuple(previous),
            tuple(outcomes),
            trial,
            index,
            prompts.FILES[template],
        )
        query = Query(prompts.messages(prompt, views), context, deadline)
        with _waiting():  # another trial computes meanwhile
            reply, reused_from = self._reply(query, trace, trial, prompt)
        images = _keep_views(trace, index, views)
        plan, error, note = self._plan(trace, index, reply)
        flags = None
        if plan is not None:
            flags = violation_flags(
                self.scene.task.rules,
                [*trace.events, *planned_events(self.scene, plan)],
                self.scene.task.object_names,
            )
            trace.iterations.append(flags)
        asked = Asked(template, prompt, state, images, views is None, reply, reused_from, render_s)
        trace.queries.append(self._record(index, asked, plan, error, note, flags))
        return plan

    def _views(self, trace: Trace) -> tuple[Views | None, float]:
        """The front and top views, for a model that takes images, and the seconds taken."""
        if not self.model.takes_images:
            return None, 0.0
        t0 = time.perf_counter()
        views = self.draw(self.scene.data)
        render_s = time.perf_counter() - t0
        trace.render_s += render_s
        return views, render_s

    def _reply(
        self, query: Query, trace: Trace, trial: int, prompt: str
    ) -> tuple[Reply, str | None]:
        """The model's reply; every planner's first is the one answer to the open-loop
        prompt of this initial condition (protocol), shared through the pairing."""
        pairing, reused_from = self.pairing, None
        if query.context.query_index == 0 and pairing is not None:
            scenario = pairing.scenario
            reply, reused_from = pairing.answers.answer(
                answer_key(scenario.pair_key, trial, prompt),
                f"{scenario.label} trial {trial:02d} (scenario {scenario.key})",
                lambda: self.model.complete(query),
            )
            trace.first_plan_from = reused_from or "fresh"
        else:
            reply = self.model.complete(query)
        index = query.context.query_index
        trace.model_s += reply.latency_s
        trace.notes.extend(f"query {index}: {note}" for note in reply.notes)
        if reply.finish_reason not in (None, "length", *ANSWERED):
            trace.notes.append(f"query {index}: finish_reason {reply.finish_reason!r}")
        return reply, reused_from

    def _plan(
        self, trace: Trace, index: int, reply: Reply
    ) -> tuple[list[Action] | None, str | None, str | None]:
        """The parsed plan (None on a generation failure), the parse error, and the note of a
        plan cut to ``max_plan_actions``."""
        try:
            plan = _parse(reply)
        except PlanParseError as err:
            trace.generation_failures += 1
            return None, str(err), None
        if len(plan) <= self.max_plan_actions:
            return plan, None, None
        size = f"at least {len(plan)}" if len(plan) >= MAX_ACTIONS else str(len(plan))
        note = f"plan of {size} actions cut to max_plan_actions={self.max_plan_actions}"
        trace.notes.append(f"query {index}: {note}")
        return plan[: self.max_plan_actions], None, note

    def _record(
        self,
        index: int,
        asked: Asked,
        plan: list[Action] | None,
        error: str | None,
        note: str | None,
        flags: list[bool] | None,
    ) -> QueryRecord:
        reply, rules = asked.reply, self.scene.task.rules
        return QueryRecord(
            index=index,
            template=asked.template,
            prompt=asked.prompt,
            state=asked.state,
            images=asked.images,
            images_dropped=asked.images_dropped,
            response=reply.text,
            plan=tuple(str(a) for a in plan) if plan is not None else None,
            parse_error=error,
            plan_note=note,
            violations=sum(flags) if flags is not None else None,
            violated_rules=tuple(str(r) for r, f in zip(rules, flags or [], strict=False) if f),
            prompt_tokens=reply.prompt_tokens,
            completion_tokens=reply.completion_tokens,
            cost_usd=reply.cost_usd,
            shared_cost_usd=reply.shared_cost_usd,
            cache_hit=reply.cache_hit,
            latency_s=reply.latency_s,
            render_s=asked.render_s,
            finish_reason=reply.finish_reason,
            reused_from=asked.reused_from,
        )


@dataclass(frozen=True)
class Asked:
    """What one query sent and got back, before it is recorded."""

    template: str
    prompt: str
    state: str
    images: tuple[str, ...]
    images_dropped: bool
    reply: Reply
    reused_from: str | None
    render_s: float


def _keep_views(trace: Trace, index: int, views: Views | None) -> tuple[str, ...]:
    """Keep the views sent among the trial's images; their names."""
    if views is None:
        return ()
    names = (f"q{index:02d}_front.png", f"q{index:02d}_top.png")
    trace.images[names[0]], trace.images[names[1]] = views.front, views.top
    if views.front_pixels is not None:
        trace.pixels[names[0]] = views.front_pixels
    if views.top_pixels is not None:
        trace.pixels[names[1]] = views.top_pixels
    return names


# Trials of a process that compute at once; the others wait for their model, or for a slot. Two:
# one runs Python while the other may be in MuJoCo, GL, PNG or SQLite code, which release the
# interpreter lock. Sixteen trial threads computing together only slowed each other down
# (docs/performance.md: 16 trials at 16 workers, 19.5 and 21.1 s without, 16.6 and 18.2 s
# with two slots, 17.6 and 18.8 s with one).
COMPUTE_SLOTS = threading.BoundedSemaphore(2)


@contextlib.contextmanager
def _waiting() -> Iterator[None]:
    """Give this thread's compute slot up while it waits for its model."""
    COMPUTE_SLOTS.release()
    try:
        yield
    finally:
        COMPUTE_SLOTS.acquire()


def _parse(reply: Reply) -> list[Action]:
    """The reply's plan; a reply cut at the token limit is never run as a shorter plan."""
    if reply.finish_reason == "length":
        raise PlanParseError(
            "truncated: the reply was cut at the token limit (finish_reason length)"
        )
    return parse_plan(reply.text)
