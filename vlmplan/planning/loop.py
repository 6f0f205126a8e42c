"""The planning loop of ``protocol.md``, run on one initial condition: ask, execute, and let
the planner (``vlmplan/planners``) say when to replan and when to stop."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from vlmplan.conditions import initial_condition
from vlmplan.credentials import redact
from vlmplan.metrics import trial_metrics
from vlmplan.models.base import ModelFatalError, ModelServiceError, PlannerModel
from vlmplan.motion.executor import MotionExecutor
from vlmplan.parsing import Action
from vlmplan.planner_spec import PlannerSpec
from vlmplan.planners import Planner
from vlmplan.planning.ask import COMPUTE_SLOTS, Asker, Pairing, Trace, planned_events
from vlmplan.planning.pairing import FirstAnswers
from vlmplan.planning.settings import TrialSettings
from vlmplan.planning.view_cache import ViewCache
from vlmplan.records import ActionRecord, TrialRecord
from vlmplan.render import SharedRenderer, Views, encode_png, shared_renderer
from vlmplan.scenario import Scenario
from vlmplan.storyboard import storyboard
from vlmplan.tasks.rules import PlaceEvent, final_logical_plan, violation_flags
from vlmplan.tasks.scene import Scene
from vlmplan.tasks.spec import TaskSpec

__all__ = ["PlannerSpec", "TrialRunner", "TrialSettings"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Ending:
    """How a trial ended: its end reason, and why it is invalid (empty when valid)."""

    reason: str
    invalid_reason: str = ""
    invalid_cause: str = ""  # "service", "motion" or "internal"


class TrialRunner:
    """Runs trials of one scenario and planner; the scene, executor and asker are reused.
    The planner decides the prompts, when to replan and when to stop; the runner executes."""

    def __init__(
        self,
        task: TaskSpec,
        model: PlannerModel,
        planner: Planner,
        settings: TrialSettings | None = None,
        scenario: Scenario | None = None,
        first_answers: FirstAnswers | None = None,
        view_cache: ViewCache | None = None,
    ) -> None:
        """``first_answers``: the store of first answers the OL -> CL pairing shares (None:
        every trial asks its own); ``view_cache``: views drawn before, by state (None: each is
        drawn)."""
        self.task, self.model, self.planner = task, model, planner
        self.view_cache = view_cache
        settings = settings or TrialSettings()
        self.settings, self.scenario = settings, scenario
        self.last_pixels: dict[str, np.ndarray] = {}  # the last trial's views, as arrays
        self.spec = planner.resolve(task.k)
        self.scene = Scene(task)
        self.executor = MotionExecutor(self.scene, release_checks=settings.release_checks)
        self.executor.film_fps = settings.video_fps
        pairing = None
        if first_answers is not None and scenario is not None:
            pairing = Pairing(first_answers, scenario)
        self.asker = Asker(
            self.scene,
            self.executor,
            model,
            planner,
            self.spec,
            self._views,
            settings.max_plan_actions,
            pairing,
        )

    def _renderer(self) -> SharedRenderer:
        """The process's renderer of this task (shared by the job's trial threads)."""
        return shared_renderer(self.task, self.settings.width, self.settings.height)

    def _views(self, data: object) -> Views:
        """The two views of ``data``: from the view cache where this state was drawn before."""
        if self.view_cache is not None:
            return self.view_cache.views(self._renderer(), data)
        return self._renderer().views(data)

    def close(self) -> None:
        """Nothing of the runner's own is left open (the shared renderer closes at exit), and
        its asker no longer holds it (``draw`` is this runner's method): the runner and its
        scene go when the job lets go of them, not at some later collection of reference
        cycles. The scene's copy of the task's model (about 60 MB) goes to the next scene of
        the task (:class:`~vlmplan.tasks.scene.ModelCopies`)."""
        self.asker.draw = _closed
        self.scene.close()

    # -- the loop --------------------------------------------------------------------------------
    def run(self, index: int) -> tuple[TrialRecord, dict[str, bytes]]:
        """One trial on initial condition ``index``: the record and the PNGs that were sent.
        It computes in one of the process's :data:`COMPUTE_SLOTS`, given up while it waits
        for its model."""
        with COMPUTE_SLOTS:
            return self._run(index)

    def _run(self, index: int) -> tuple[TrialRecord, dict[str, bytes]]:
        start = time.perf_counter()
        timeout = self.settings.trial_timeout
        deadline = time.monotonic() + timeout if timeout else None
        self.scene.reset(initial_condition(self.task, index).as_dict())
        self.executor.reset()
        trace = Trace()
        # The start, rendered at the end with the last view: a text-only model's trial then makes
        # its renderer after its model waits, not before its first query.
        start_qpos = self.scene.data.qpos.copy() if self.settings.scene_views else None
        ending = self._attempt(trace, index, deadline)
        if start_qpos is not None:
            try:
                self._keep_scene_views(trace, start_qpos)
            except Exception as err:  # a scene the renderer cannot draw: the record goes on
                trace.notes.append(f"scene views not rendered: {type(err).__name__}: {err}")
        record = self._record(index, trace, ending, start)
        if trace.frames:
            trace.images["motion.gif"] = _gif(trace.frames, self.settings.video_fps)
        if self.settings.storyboard:
            trace.images["storyboard.png"] = storyboard(record, trace.images, trace.pixels)
        self.last_pixels = trace.pixels  # the views as arrays: the trial page need not decode
        return record, trace.images

    def _attempt(self, trace: Trace, index: int, deadline: float | None) -> Ending:
        """Plan and act until the planner stops; what made a trial invalid, if anything."""
        try:
            return Ending(self._plan_and_act(trace, index, deadline))
        except ModelFatalError:
            raise  # no trial can run as configured: the job stops
        except ModelServiceError as err:
            return Ending("invalid", redact(f"model service failed: {err}"), "service")
        except _Invalid as err:
            return Ending("invalid", str(err), "motion")
        except Exception as err:  # a bug or a library fault is never the planner's doing
            log.exception("trial %d: internal error", index)
            reason = redact(f"internal error: {type(err).__name__}: {err}")[:500]
            return Ending("invalid", reason, "internal")

    def _plan_and_act(self, trace: Trace, index: int, deadline: float | None) -> str:
        """The protocol's loop: the first plan from the open-loop prompt, then each plan
        executed until the goal, a failed action or the planner's replan; the planner says
        when the trial ends. Returns the end reason."""
        plan = self.asker.ask(trace, index, [], [], deadline)
        while plan is not None:
            trace.plan, trace.outcomes = plan, []
            if self._act(trace, plan):
                return "goal achieved"
            failed = bool(trace.outcomes) and not trace.outcomes[-1][0]
            reason = self.planner.stop_reason(self.spec, failed, len(trace.queries))
            if reason:
                return reason
            plan = self.asker.ask(trace, index, plan, trace.outcomes, deadline)
        return "generation failure"

    def _act(self, trace: Trace, plan: list[Action]) -> bool:
        """Execute the plan's actions in order until one fails or the planner replans: whether
        the goal was achieved. A motion stack failure makes the trial invalid."""
        for since_plan, action in enumerate(plan, start=1):
            outcome = self.executor.execute(action.name, action.objects, action.params)
            if outcome.success and self.settings.video_fps:
                self._film(trace)
            trace.actions.append(
                ActionRecord(
                    query=len(trace.queries) - 1,
                    action=str(action),
                    success=outcome.success,
                    feedback=outcome.feedback,
                    robot_s=outcome.robot_s,
                    motion_s=outcome.motion_s,
                    rejection=outcome.rejection,
                    rejection_detail=outcome.rejection_detail,
                )
            )
            if outcome.system_error:
                raise _Invalid(f"motion stack failure: {outcome.feedback}")
            trace.outcomes.append((outcome.success, outcome.feedback))
            if not outcome.success:
                return False
            if action.name == "place":
                obj = action.objects[0]
                pos = self.scene.object_pose(obj).pos
                where = self.scene.logical_receptacle_of_point((pos[0], pos[1]))
                trace.events.append(PlaceEvent(obj, where))
            if self._goal_achieved():
                return True
            if self.planner.replan_now(self.spec, since_plan, len(trace.queries)):
                return False
        return False

    def _record(self, index: int, trace: Trace, ending: Ending, start: float) -> TrialRecord:
        """The trial's record: its queries, actions, metrics and timings."""
        task, spec = self.task, self.spec
        goal = self._goal_achieved()
        executed_flags = violation_flags(task.rules, trace.events, task.object_names)
        final_events = self._final_plan(trace, goal)
        final_flags = violation_flags(task.rules, final_events, task.object_names)
        metrics = trial_metrics(
            trace.iterations, goal, executed_flags, final_flags, self.settings.corrections
        )
        return TrialRecord(
            env=task.id,
            model=self.model.id,
            planner=spec.id,
            trial=index,
            horizon=spec.horizon,
            warm_start=spec.warm_start if spec.closed_loop else None,
            budget=spec.budget,
            valid=not ending.invalid_reason,
            invalid_reason=ending.invalid_reason,
            end_reason=ending.reason,
            queries=tuple(trace.queries),
            actions=tuple(trace.actions),
            metrics=metrics,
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
            invalid_cause=ending.invalid_cause,
            first_plan_from=trace.first_plan_from if trace.queries else "",
            broken_rules=tuple(
                str(r) for r, f in zip(task.rules, executed_flags, strict=True) if f
            ),
        )

    def _final_plan(self, trace: Trace, goal: bool) -> list[PlaceEvent]:
        """The final logical plan: what was executed, then the unexecuted rest of the last plan
        that parsed (a failed action was not executed, so it belongs to the rest)."""
        failed = bool(trace.outcomes) and not trace.outcomes[-1][0]
        rest = trace.plan[len(trace.outcomes) - 1 if failed else len(trace.outcomes) :]
        return final_logical_plan(trace.events, planned_events(self.scene, rest), goal)

    def _keep_scene_views(self, trace: Trace, start_qpos: np.ndarray) -> None:
        """``final_front.png`` and, where no query image shows the start (a model that takes
        none), ``initial_front.png``: the report's scene figure."""
        t0 = time.perf_counter()
        scene = self.scene
        if not self.model.takes_images:
            final = scene.data.qpos.copy()
            scene.data.qpos[:] = start_qpos
            self._mj_forward()
            trace.images["initial_front.png"] = encode_png(
                self._renderer().render(scene.data, "front")
            )
            scene.data.qpos[:] = final
            self._mj_forward()
        final = self._renderer().render(scene.data, "front")
        trace.images["final_front.png"] = encode_png(final)
        trace.pixels["final_front.png"] = final
        trace.render_s += time.perf_counter() - t0

    def _film(self, trace: Trace) -> None:
        """Render the front view of the last action's frames (for ``record.video``)."""
        scene = self.scene
        final = scene.data.qpos.copy()
        for qpos in self.executor.last_frames:
            scene.data.qpos[:] = qpos
            self._mj_forward()
            trace.frames.append(self._renderer().render(scene.data, "front").copy())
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


def _closed(data: object) -> Views:
    raise RuntimeError("this trial runner is closed")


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
