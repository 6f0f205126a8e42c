"""Replay: answer each query from a recorded scenario run's responses, in order, without
calling any model; then say where the simulator's outcome differs from the record.

It re-scores old runs after a fix, and checks that a result reproduces on another machine
(the response cache cannot: its keys hold image bytes, which differ between renderers).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

from vlmplan.models.base import ModelBase, ModelConfigError, ModelServiceError, Query, Reply
from vlmplan.planners import Planner
from vlmplan.records import TrialRecord
from vlmplan.retry import retrying
from vlmplan.store import (
    KIND,
    PARENT,
    check_store,
    latest_by_trial,
    resolve_uri,
    search_all_runs,
    trial_records,
)
from vlmplan.uris import redact, register_uri_secrets

# What a scenario run records of its planner (its params, as vlmplan.tracking writes them),
# compared with the replaying job's.
PLANNER_PARAMS = ("planner", "horizon", "warm_start", "budget")


class ReplayModel(ModelBase):
    queries_free = True  # replies read from a store

    def __init__(
        self,
        *,
        source: str | None,
        tracking_uri: str | None,
        expect_env: str | None,
        expect_planner: Mapping[str, Any] | Planner | str | None,
        **common: Any,
    ) -> None:
        """The fields of :class:`~vlmplan.models.configs.ReplayConfig`."""
        super().__init__(**common)
        self.source = source
        self.uri = resolve_uri(tracking_uri)
        self.expect_env = expect_env
        self.expect_planner = expect_planner
        self.takes_images = False
        self.recorded: dict[int, TrialRecord] = {}
        self.source_params: dict[str, str] = {}
        self._lock = threading.Lock()

    def describe(self) -> dict[str, str]:
        model = self.source_params.get("model_string", "?")
        return {"model_string": f"replay of {self.source} ({model})", "endpoint": redact(self.uri)}

    def check_ready(self) -> None:
        """Load the source run's trial records; its task and planner must match this job's."""
        if not self.source:
            raise ModelConfigError("model=replay needs model.source=<scenario run id>")
        from mlflow.tracking import MlflowClient

        register_uri_secrets(self.uri)
        check_store(self.uri)  # a server that does not answer, or hangs: within the wait budget
        client = MlflowClient(tracking_uri=self.uri)
        try:
            source = self.source
            run = retrying("get source run", lambda: client.get_run(source))
        except Exception as err:
            raise ModelConfigError(
                f"model.source={self.source}: no such run in {redact(self.uri)} "
                f"({type(err).__name__})"
            ) from err
        if run.data.tags.get(KIND) != "scenario":
            raise ModelConfigError(f"model.source={self.source} is not a vlmplan scenario run")
        self.source_params = dict(run.data.params)
        self._check_source("env", {"env": self.expect_env} if self.expect_env else {})
        self._check_source("planner", self._expected_planner())
        # The recorded responses are text: a text-only replay; images would not change them.
        trials = search_all_runs(
            client,
            run.info.experiment_id,
            f"tags.`{PARENT}` = '{self.source}' and attributes.status = 'FINISHED'",
        )
        for trial in latest_by_trial(trials).values():  # the latest record of each trial
            record = self._record_of(client, trial)
            self.recorded[record.trial] = record
        if not self.recorded:
            raise ModelConfigError(f"model.source={self.source} has no finished trial runs")

    def _expected_planner(self) -> dict[str, str]:
        """This job's planner as a scenario run records it: its id, resolved horizon (for the
        task's k), warm start and query budget; from the planner's id alone where only that is
        known."""
        want = self.expect_planner
        if want is None:
            return {}
        if isinstance(want, str):
            return {"planner": want}
        from vlmplan.planners import build_planner
        from vlmplan.tasks import get_task

        # the planner node, or the planner Hydra built from it (instantiating the model builds
        # every nested node that names a _target_)
        planner = want if isinstance(want, Planner) else build_planner(dict(want))
        if self.expect_env is None:
            return {"planner": planner.id}
        spec = planner.resolve(get_task(self.expect_env).k)
        recorded = (spec.id, str(spec.horizon), str(spec.warm_start), str(spec.budget))
        return dict(zip(PLANNER_PARAMS, recorded, strict=True))

    def _check_source(self, what: str, want: dict[str, str]) -> None:
        """The source must have recorded ``want``: its first key always, the others where the
        source recorded them (a run of an older version may not have)."""
        if not want:
            return
        first, *rest = want
        keys = [first, *(k for k in rest if k in self.source_params)]
        had = {k: self.source_params.get(k) for k in keys}
        if any(had[k] != want[k] for k in keys):
            raise ModelConfigError(
                f"model.source={self.source} recorded {_shown(had)}, but this job has "
                f"{_shown({k: want[k] for k in keys})} (replay it with the source's {what})"
            )

    def _record_of(self, client: Any, trial: Any) -> TrialRecord:
        """A trial run's ``trial.json`` as a record; one that is not (not JSON, fields missing)
        is a :class:`ModelConfigError` naming the run and the file."""
        try:
            ((_, record),) = trial_records(client, [trial])
        except (ValueError, KeyError, TypeError, AttributeError, OSError) as err:
            raise ModelConfigError(
                f"model.source={self.source}: trial run {trial.info.run_id} has a trial.json "
                f"that is not a trial record ({type(err).__name__}: {str(err)[:200]}); replay "
                "another scenario run, or record this one again"
            ) from err
        return record

    def complete(self, query: Query) -> Reply:
        ctx = query.context
        record = self.recorded.get(ctx.trial)
        if record is None:
            raise ModelServiceError(f"replay: run {self.source} recorded no trial {ctx.trial}")
        if ctx.query_index >= len(record.queries):
            raise ModelServiceError(
                f"replay: trial {ctx.trial} recorded {len(record.queries)} queries; the replay asks for query "
                f"{ctx.query_index + 1} (the outcome diverged earlier)"
            )
        recorded = record.queries[ctx.query_index]
        if recorded.response is None:
            raise ModelServiceError(
                f"replay: trial {ctx.trial} query {ctx.query_index} has no recorded response"
            )
        return Reply(
            recorded.response, recorded.prompt_tokens, recorded.completion_tokens, 0.0, True, 0.0
        )

    def review(self, record: TrialRecord) -> list[str]:
        """Where the replayed trial differs from the recorded one (empty: it reproduces)."""
        old = self.recorded.get(record.trial)
        if old is None:
            return [f"trial {record.trial}: nothing recorded"]
        notes = []
        if old.metrics != record.metrics:
            notes.append(
                f"trial {record.trial}: metrics differ: recorded {old.metrics}, replayed {record.metrics}"
            )
        for i, (a, b) in enumerate(zip(old.actions, record.actions, strict=False)):
            if (a.action, a.success) != (b.action, b.success):
                notes.append(
                    f"trial {record.trial}: action {i} {a.action}: recorded "
                    f"{'success' if a.success else 'failed'} ({a.feedback}), replayed "
                    f"{'success' if b.success else 'failed'} ({b.feedback})"
                )
                break
        if len(old.actions) != len(record.actions):
            notes.append(
                f"trial {record.trial}: {len(old.actions)} actions recorded, {len(record.actions)} replayed"
            )
        if old.valid != record.valid:
            notes.append(
                f"trial {record.trial}: validity differs: recorded {old.valid}, replayed {record.valid}"
            )
        return notes


def _shown(values: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in values.items())
