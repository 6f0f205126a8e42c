"""Replay: answer each query from a recorded scenario run's responses, in order, without
calling any model; then say where the simulator's outcome differs from the record.

It re-scores old runs after a fix, and checks that a result reproduces on another machine
(the response cache cannot: its keys hold image bytes, which differ between renderers).
"""

from __future__ import annotations

import threading
from typing import Any

from vlmplan.models.base import ModelBase, ModelConfigError, ModelServiceError, Query, Reply
from vlmplan.records import TrialRecord
from vlmplan.store import KIND, PARENT, resolve_uri, search_all_runs, trial_records


class ReplayModel(ModelBase):
    def __init__(
        self,
        *,
        source: str | None,
        tracking_uri: str | None,
        expect_env: str | None,
        expect_planner: str | None,
        **common: Any,
    ) -> None:
        """The fields of :class:`~vlmplan.models.configs.ReplayConfig`."""
        super().__init__(**common)
        self.source = source
        self.uri = resolve_uri(tracking_uri)
        self.expect = {"env": expect_env, "planner": expect_planner}
        self.takes_images = False
        self.recorded: dict[int, TrialRecord] = {}
        self.source_params: dict[str, str] = {}
        self._lock = threading.Lock()

    def describe(self) -> dict[str, str]:
        model = self.source_params.get("model_string", "?")
        return {"model_string": f"replay of {self.source} ({model})", "endpoint": self.uri}

    def check_ready(self) -> None:
        """Load the source run's trial records; its task and planner must match this job's."""
        if not self.source:
            raise ModelConfigError("model=replay needs model.source=<scenario run id>")
        from mlflow.tracking import MlflowClient

        client = MlflowClient(tracking_uri=self.uri)
        try:
            run = client.get_run(self.source)
        except Exception as err:
            raise ModelConfigError(
                f"model.source={self.source}: no such run in {self.uri} ({type(err).__name__})"
            ) from err
        if run.data.tags.get(KIND) != "scenario":
            raise ModelConfigError(f"model.source={self.source} is not a vlmplan scenario run")
        self.source_params = dict(run.data.params)
        for key, want in self.expect.items():
            if want is not None and self.source_params.get(key) != want:
                raise ModelConfigError(
                    f"model.source={self.source} recorded {key}={self.source_params.get(key)}, but this job has {key}={want}"
                )
        # The recorded responses are text: a text-only replay; images would not change them.
        trials = search_all_runs(
            client,
            run.info.experiment_id,
            f"tags.`{PARENT}` = '{self.source}' and attributes.status = 'FINISHED'",
        )
        for _, record in trial_records(client, trials):
            self.recorded.setdefault(record.trial, record)
        if not self.recorded:
            raise ModelConfigError(f"model.source={self.source} has no finished trial runs")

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
