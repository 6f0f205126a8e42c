"""What every planner model offers the loop: answer a query with text, or fail as a service."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    from vlmplan.parsing import Action
    from vlmplan.tasks.rules import PlaceEvent
    from vlmplan.tasks.scene import Scene, SceneState
    from vlmplan.tasks.spec import TaskSpec


class ModelServiceError(RuntimeError):
    """The model's service failed (after retries): the trial is invalid, not the planner's fault."""


class ModelFatalError(RuntimeError):
    """A failure no retry can fix (a refused key, an unknown model, a request the service
    rejects as malformed): the job stops at once, naming the cause and what to change."""


class ModelConfigError(ValueError):
    """A model that cannot run as configured (a missing key, a missing package)."""


class Outcome(Protocol):
    """What a simulated action tells a planner."""

    @property
    def success(self) -> bool: ...

    @property
    def feedback(self) -> str: ...

    @property
    def motion_s(self) -> float: ...


class Sandbox(Protocol):
    """Scratch simulation a scripted planner may run (``vlmplan.motion.sandbox``)."""

    @property
    def scene(self) -> Scene: ...

    @property
    def release_checks(self) -> bool: ...

    def load(self, state: SceneState) -> None: ...

    def pick(self, obj: str) -> Outcome: ...

    def place(self, obj: str, x: float, y: float, theta: float) -> Outcome: ...

    def snapshot(self) -> object: ...

    def restore(self, snap: object) -> None: ...


@dataclass(frozen=True)
class PlanningContext:
    """Privileged facts for scripted planners (the oracle); language models never see them.
    ``state`` is a frozen copy of the live scene; ``sandbox`` makes a scratch simulation of the
    task (the planning layer passes the motion stack's)."""

    task: TaskSpec
    state: SceneState
    sandbox: Callable[[TaskSpec], Sandbox]
    executed: tuple[PlaceEvent, ...]
    previous_plan: tuple[Action, ...]
    previous_outcomes: tuple[tuple[bool, str], ...]
    trial: int
    query_index: int
    template: str  # the prompt asked (``planning.prompts``: open loop, closed loop, no warm start)


@dataclass(frozen=True)
class Query:
    messages: list[dict[str, Any]]
    context: PlanningContext
    deadline: float | None = None  # time.monotonic() by which the trial must end


@dataclass(frozen=True)
class Reply:
    text: str
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0
    cache_hit: bool = False
    latency_s: float = 0.0
    notes: tuple[str, ...] = ()  # what the trial record should say about this reply
    finish_reason: str | None = None  # as the service reported it; None where it has none
    # a first answer shared with another planner's trial: what the trial that asked paid for
    # it (usd_per_completed charges it to every planner that uses it)
    shared_cost_usd: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """What a store keeps of an answer (the response cache, the first answers):
        :meth:`from_dict` reads it back."""
        return {
            "text": self.text,
            "prompt_tokens": self.prompt_tokens,
            "completion_tokens": self.completion_tokens,
            "cost_usd": self.cost_usd,
            "finish_reason": self.finish_reason,
        }

    @classmethod
    def from_dict(cls, stored: dict[str, Any]) -> Reply:
        """The reply :meth:`to_dict` kept (a count or a price missing from it is 0)."""
        return cls(
            text=stored["text"],
            prompt_tokens=stored.get("prompt_tokens", 0),
            completion_tokens=stored.get("completion_tokens", 0),
            cost_usd=stored.get("cost_usd", 0.0),
            finish_reason=stored.get("finish_reason"),
        )

    def reused(self) -> Reply:
        """This answer given again from a store: a cache hit, with its tokens, no cost (paid
        for once, by the query that asked) and no latency."""
        return replace(self, cost_usd=0.0, cache_hit=True, latency_s=0.0)

    def shared(self) -> Reply:
        """This answer given to another planner's trial (the OL -> CL first answer): reused,
        with what the asker paid kept as :attr:`shared_cost_usd`."""
        return replace(self.reused(), shared_cost_usd=self.cost_usd)


class ModelBase:
    """What every model is built with (:class:`~vlmplan.models.configs.ModelSchema`): its id,
    the trial's time limit, and the request settings (a model that sends no request has
    nothing to time out or retry). A model's constructor takes its own fields and hands these
    on as ``**common``."""

    takes_images: bool = False
    # no query costs money or a service's quota (a scripted or local model): a job's trials
    # may start before its store has answered (vlmplan.recorder.RemoteTracker.begin_unasked)
    queries_free: bool = False

    def __init__(self, *, id: str, trial_timeout: float, timeout: float, num_retries: int) -> None:
        self.id = id
        self.trial_timeout = float(trial_timeout)
        self.timeout = float(timeout)
        self.num_retries = int(num_retries)

    def warm_up(self) -> None:
        """Load what the first query needs (an import, weights) before the job waits for its
        store. Optional: the job calls it where a model has it (:func:`vlmplan.run.warm_up`)."""


class PlannerModel(Protocol):
    id: str
    takes_images: bool

    def check_ready(self) -> None:
        """Raise :class:`ModelConfigError` if the model cannot run (before any trial)."""

    def complete(self, query: Query) -> Reply:
        """Answer one query; raise :class:`ModelServiceError` when the service fails."""

    def describe(self) -> dict[str, str]:
        """What to record about the model: its string and serving endpoint."""


def message_text(messages: Sequence[dict[str, Any]]) -> str:
    """The text parts of a message list (what a text-only model reads)."""
    parts = []
    for message in messages:
        content = message["content"]
        if isinstance(content, str):
            parts.append(content)
        else:
            parts.extend(c["text"] for c in content if c.get("type") == "text")
    return "\n".join(parts)
