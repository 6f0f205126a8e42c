"""The planning loop of ``protocol.md``: one general closed-loop planner (any horizon, warm
start on or off, query budget 2k/N) and open loop, run on one initial condition."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

from vlmplan.conditions import initial_condition
from vlmplan.credentials import redact
from vlmplan.metrics import trial_metrics, violation_flags
from vlmplan.models.base import (
    ModelFatalError,
    ModelServiceError,
    PlannerModel,
    PlanningContext,
    Query,
    Reply,
)
from vlmplan.motion.executor import MotionExecutor
from vlmplan.motion.sandbox import MotionSandbox
from vlmplan.parsing import MAX_ACTIONS, Action, PlanParseError, parse_plan
from vlmplan.planning import prompts
from vlmplan.planning.pairing import FirstAnswers, answer_key
from vlmplan.records import ActionRecord, QueryRecord, TrialRecord
from vlmplan.render import SharedRenderer, encode_png, shared_renderer
from vlmplan.scenario import Scenario
from vlmplan.storyboard import storyboard
from vlmplan.tasks.rules import PlaceEvent
from vlmplan.tasks.scene import Scene
from vlmplan.tasks.spec import TaskSpec
from vlmplan.tasks.state_text import domain_description, state_text

log = logging.getLogger(__name__)
# Finish reasons that mean the text is the model's whole answer; "length" means it was cut.
ANSWERED = ("stop", "tool_calls", "function_call", "eos", "end_turn")


@dataclass(frozen=True)
class PlannerSpec:
    """A planner resolved for a task: horizon N in actions and the query budget."""

    id: str
    closed_loop: bool
    horizon: int | None
    warm_start: bool
    budget: int

    @classmethod
    def resolve(
        cls, planner_id: str, kind: str, horizon: str | int, warm_start: bool, k: int
    ) -> PlannerSpec:
        if kind == "open_loop":
            return cls(planner_id, False, None, False, 1)
        n = (
            {"full": k, "half": k // 2, "short": 2}.get(horizon, horizon)
            if isinstance(horizon, str)
            else int(horizon)
        )
        if not isinstance(n, int) or n < 1:
            raise ValueError(
                f"planner.horizon={horizon!r}: allowed full, half, short or an integer >= 1"
            )
        return cls(planner_id, True, n, bool(warm_start), max(2, (2 * k) // n))


@dataclass
class _Trace:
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


class TrialRunner:
    """Runs trials of one scenario and planner; the scene, executor and renderer are reused."""

    def __init__(
        self,
        task: TaskSpec,
        model: PlannerModel,
        planner: PlannerSpec,
        width: int = 640,
        height: int = 480,
        max_plan_actions: int = 200,
        video_fps: float = 0.0,
        scenario: Scenario | None = None,
        first_answers: FirstAnswers | None = None,
        release_checks: bool = False,
        scene_views: bool = False,
        trial_timeout: float | None = None,
        storyboard: bool = False,
    ) -> None:
        self.task = task
        self.scenario = scenario
        self.first_answers = first_answers  # None: every trial asks its first query itself
        # True: keep the front view at the start (where no query image shows it) and at the end
        # (``initial_front.png``, ``final_front.png``), for the report's scene figure.
        self.scene_views = scene_views
        self.trial_timeout = trial_timeout  # seconds; every query of a trial must end by then
        self.storyboard = storyboard  # True: storyboard.png among the trial's images
        self._deadline: float | None = None
        self.model = model
        self.planner = planner
        self.scene = Scene(task)
        self.executor = MotionExecutor(self.scene, release_checks=release_checks)
        self.max_plan_actions = max_plan_actions
        self.video_fps = video_fps
        self.executor.film_fps = video_fps
        self._size = (width, height)

    @property
    def renderer(self) -> SharedRenderer:
        """The process's renderer of this task (shared by the job's trial threads)."""
        return shared_renderer(self.task, *self._size)

    def close(self) -> None:
        """Nothing of the runner's own is left open (the shared renderer closes at exit)."""

    # -- the loop --------------------------------------------------------------------------------
    def run(self, index: int) -> tuple[TrialRecord, dict[str, bytes]]:
        """One trial on initial condition ``index``: the record and the PNGs that were sent.
        It computes in one of the process's :data:`COMPUTE_SLOTS`, given up while it waits
        for its model."""
        with COMPUTE_SLOTS:
            return self._run(index)

    def _run(self, index: int) -> tuple[TrialRecord, dict[str, bytes]]:
        start = time.perf_counter()
        self._deadline = time.monotonic() + self.trial_timeout if self.trial_timeout else None
        task, scene, planner = self.task, self.scene, self.planner
        scene.reset(initial_condition(task, index).as_dict())
        self.executor.reset()
        trace = _Trace()
        invalid_reason = invalid_cause = ""
        end_reason = ""
        plan: list[Action] | None = None
        outcomes: list[tuple[bool, str]] = []
        last_plan: list[Action] = []
        last_outcomes: list[tuple[bool, str]] = []
        # The start, rendered at the end with the last view: a text-only model's trial then makes
        # its renderer after its model waits, not before its first query.
        start_qpos = scene.data.qpos.copy() if self.scene_views else None
        try:
            plan = self._ask(trace, index, prompts.OPEN_LOOP, [], [])
            while True:
                if plan is None:
                    end_reason = "generation failure"
                    break
                outcomes = []
                last_plan, last_outcomes = plan, outcomes
                replan = False
                for since_plan, action in enumerate(plan, start=1):
                    outcome = self.executor.execute(action.name, action.objects, action.params)
                    if outcome.success and self.video_fps:
                        self._film(trace)
                    trace.actions.append(
                        ActionRecord(
                            len(trace.queries) - 1,
                            str(action),
                            outcome.success,
                            outcome.feedback,
                            outcome.robot_s,
                            outcome.motion_s,
                        )
                    )
                    if outcome.system_error:
                        raise _Invalid(f"motion stack failure: {outcome.feedback}")
                    outcomes.append((outcome.success, outcome.feedback))
                    if not outcome.success:
                        replan = True
                        break
                    if action.name == "place":
                        obj = action.objects[0]
                        pos = scene.object_pose(obj).pos
                        trace.events.append(
                            PlaceEvent(obj, scene.logical_receptacle_of_point((pos[0], pos[1])))
                        )
                    if self._goal_achieved():
                        end_reason = "goal achieved"
                        break
                    used = len(trace.queries)
                    if (
                        planner.closed_loop
                        and since_plan == planner.horizon
                        and used < planner.budget
                    ):
                        replan = True
                        break
                else:
                    replan = True  # the plan ran out before the goal
                if end_reason:
                    break
                if not planner.closed_loop:
                    end_reason = "open loop: " + (
                        "an action failed" if outcomes and not outcomes[-1][0] else "plan ended"
                    )
                    break
                if len(trace.queries) >= planner.budget:
                    end_reason = "query budget spent"
                    break
                assert replan
                kind = prompts.CLOSED_LOOP if planner.warm_start else prompts.CLOSED_LOOP_NWS
                plan = self._ask(trace, index, kind, plan, outcomes)
        except ModelFatalError:
            raise  # no trial can run as configured: the job stops
        except ModelServiceError as err:
            invalid_reason = redact(f"model service failed: {err}")
            invalid_cause = "service"
        except _Invalid as err:
            invalid_reason = str(err)
            invalid_cause = "motion"
        except Exception as err:  # a bug or a library fault is never the planner's doing
            log.exception("trial %d: internal error", index)
            invalid_reason = redact(f"internal error: {type(err).__name__}: {err}")[:500]
            invalid_cause = "internal"
        if invalid_reason:
            end_reason = "invalid"

        if start_qpos is not None:
            try:
                self._keep_scene_views(trace, start_qpos)
            except Exception as err:  # a scene the renderer cannot draw: the record goes on
                trace.notes.append(f"scene views not rendered: {type(err).__name__}: {err}")
        goal = self._goal_achieved()
        names = task.object_names
        executed_flags = violation_flags(task.rules, trace.events, names)
        # The final logical plan: what was executed, then the unexecuted rest of the last plan
        # that parsed (a failed action was not executed, so it belongs to the rest).
        failed = bool(last_outcomes) and not last_outcomes[-1][0]
        rest = last_plan[len(last_outcomes) - 1 if failed else len(last_outcomes) :]
        final_events = [*trace.events, *self._planned_events(rest)]
        final_flags = violation_flags(task.rules, final_events, names)
        record = TrialRecord(
            env=task.id,
            model=self.model.id,
            planner=planner.id,
            trial=index,
            horizon=planner.horizon,
            warm_start=planner.warm_start if planner.closed_loop else None,
            budget=planner.budget,
            valid=not invalid_reason,
            invalid_reason=invalid_reason,
            end_reason=end_reason,
            queries=tuple(trace.queries),
            actions=tuple(trace.actions),
            metrics=trial_metrics(trace.iterations, goal, executed_flags, final_flags),
            final_logical_plan=tuple(f"{e.obj} -> {e.receptacle}" for e in final_events),
            executed_sequence=tuple((e.obj, e.receptacle) for e in trace.events),
            generation_failures=trace.generation_failures,
            wall_s=time.perf_counter() - start,
            model_s=trace.model_s,
            motion_s=sum(a.motion_s for a in trace.actions),
            render_s=trace.render_s,
            robot_s=sum(a.robot_s for a in trace.actions),
            notes=tuple(trace.notes),
            scenario=self.scenario.key if self.scenario else "",
            invalid_cause=invalid_cause,
            first_plan_from=trace.first_plan_from if trace.queries else "",
        )
        if trace.frames:
            trace.images["motion.gif"] = _gif(trace.frames, self.video_fps)
        if self.storyboard:
            trace.images["storyboard.png"] = storyboard(record, trace.images, trace.pixels)
        return record, trace.images

    def _keep_scene_views(self, trace: _Trace, start_qpos) -> None:
        """``final_front.png`` and, where no query image shows the start (a model that takes
        none), ``initial_front.png``: the report's scene figure."""
        t0 = time.perf_counter()
        scene = self.scene
        if not self.model.takes_images:
            final = scene.data.qpos.copy()
            scene.data.qpos[:] = start_qpos
            self._mj_forward()
            trace.images["initial_front.png"] = encode_png(
                self.renderer.render(scene.data, "front")
            )
            scene.data.qpos[:] = final
            self._mj_forward()
        final = self.renderer.render(scene.data, "front")
        trace.images["final_front.png"] = encode_png(final)
        trace.pixels["final_front.png"] = final
        trace.render_s += time.perf_counter() - t0

    def _film(self, trace: _Trace) -> None:
        """Render the front view of the last action's frames (for ``record.video``)."""
        scene = self.scene
        final = scene.data.qpos.copy()
        for qpos in self.executor.last_frames:
            scene.data.qpos[:] = qpos
            self._mj_forward()
            trace.frames.append(self.renderer.render(scene.data, "front").copy())
        scene.data.qpos[:] = final
        self._mj_forward()

    def _mj_forward(self) -> None:
        import mujoco

        mujoco.mj_forward(self.scene.model, self.scene.data)

    def _goal_achieved(self) -> bool:
        scene = self.scene
        return scene.held is None and all(
            scene.receptacle_of(o) is not None for o in self.task.object_names
        )

    def _planned_events(self, actions: list[Action]) -> list[PlaceEvent]:
        """How a plan's places read logically: into the receptacle that contains the target."""
        events = []
        for a in actions:
            if a.name == "place" and len(a.objects) == 1 and "x" in a.params and "y" in a.params:
                events.append(
                    PlaceEvent(
                        a.objects[0],
                        self.scene.logical_receptacle_of_point((a.params["x"], a.params["y"])),
                    )
                )
        return events

    def _ask(
        self, trace: _Trace, trial: int, kind: str, previous: list[Action], outcomes
    ) -> list[Action] | None:
        """One query: fill the prompt on the current state, send it, parse the plan."""
        scene = self.scene
        index = len(trace.queries)
        state = state_text(scene)
        desc = domain_description(scene)
        if kind == prompts.OPEN_LOOP:
            prompt = prompts.fill(kind, desc)
        elif kind == prompts.CLOSED_LOOP:
            prev = prompts.format_prev_plan(prompts.plan_steps(previous, outcomes))
            prompt = prompts.fill(kind, desc, self.planner.horizon, prev)
        else:
            prompt = prompts.fill(kind, desc)
        views = None
        render_s = 0.0
        if self.model.takes_images:
            t0 = time.perf_counter()
            views = self.renderer.views(scene.data)
            render_s = time.perf_counter() - t0
            trace.render_s += render_s
        context = PlanningContext(
            self.task,
            self.executor.state(),
            MotionSandbox,
            tuple(trace.events),
            tuple(previous),
            tuple(outcomes),
            trial,
            index,
            kind,
        )
        query = Query(prompts.messages(prompt, views), context, self._deadline)
        reused_from = None
        with _waiting():  # another trial computes meanwhile
            if index == 0 and self.first_answers is not None and self.scenario is not None:
                # Every planner's first plan is the one answer to the open-loop prompt (protocol).
                reply, reused_from = self.first_answers.answer(
                    answer_key(self.scenario.pair_key, trial, prompt),
                    f"{self.scenario.label} trial {trial:02d} (scenario {self.scenario.key})",
                    lambda: self.model.complete(query),
                )
                trace.first_plan_from = reused_from or "fresh"
            else:
                reply = self.model.complete(query)
        trace.model_s += reply.latency_s
        trace.notes.extend(f"query {index}: {note}" for note in reply.notes)
        if reply.finish_reason not in (None, "length", *ANSWERED):
            trace.notes.append(f"query {index}: finish_reason {reply.finish_reason!r}")
        image_names: tuple[str, ...] = ()
        if views is not None:
            image_names = (f"q{index:02d}_front.png", f"q{index:02d}_top.png")
            trace.images[image_names[0]], trace.images[image_names[1]] = views.front, views.top
            if views.front_pixels is not None:
                trace.pixels[image_names[0]] = views.front_pixels
        plan: list[Action] | None
        note = None
        try:
            plan = _parse(reply)
            if len(plan) > self.max_plan_actions:
                size = f"at least {len(plan)}" if len(plan) >= MAX_ACTIONS else str(len(plan))
                note = f"plan of {size} actions cut to max_plan_actions={self.max_plan_actions}"
                trace.notes.append(f"query {index}: {note}")
                plan = plan[: self.max_plan_actions]
            error = None
        except PlanParseError as err:
            plan, error = None, str(err)
            trace.generation_failures += 1
        flags: list[bool] | None = None
        if plan is not None:
            flags = violation_flags(
                self.task.rules,
                [*trace.events, *self._planned_events(plan)],
                self.task.object_names,
            )
            trace.iterations.append(flags)
        trace.queries.append(
            QueryRecord(
                index=index,
                kind={prompts.OPEN_LOOP: "open_loop", prompts.CLOSED_LOOP: "closed_loop"}.get(
                    kind, "closed_loop_nws"
                ),
                prompt=prompt,
                state=state,
                images=image_names,
                images_dropped=views is None,
                response=reply.text,
                plan=tuple(str(a) for a in plan) if plan is not None else None,
                parse_error=error,
                plan_note=note,
                violations=sum(flags) if flags is not None else None,
                violated_rules=tuple(
                    str(r) for r, f in zip(self.task.rules, flags or [], strict=False) if f
                ),
                prompt_tokens=reply.prompt_tokens,
                completion_tokens=reply.completion_tokens,
                cost_usd=reply.cost_usd,
                cache_hit=reply.cache_hit,
                latency_s=reply.latency_s,
                render_s=render_s,
                finish_reason=reply.finish_reason,
                reused_from=reused_from,
            )
        )
        return plan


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


def _gif(frames: list, fps: float) -> bytes:
    """An animated GIF of the frames at ``fps`` frames per second (Pillow, no extra codec)."""
    import io

    from PIL import Image

    images = [
        Image.fromarray(f).convert("P", palette=Image.Palette.ADAPTIVE, colors=128) for f in frames
    ]
    buf = io.BytesIO()
    images[0].save(
        buf, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0
    )
    return buf.getvalue()


class _Invalid(Exception):
    pass
