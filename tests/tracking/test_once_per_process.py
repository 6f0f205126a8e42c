"""MLflow once: what a process sets up of a store it does once (a launcher's worker runs many
jobs, the basic launcher all of a sweep's), and a new SQLite store is a copy of an empty one
MLflow made once, not MLflow's migrations run again. The records stay as they were."""

from __future__ import annotations

import sqlite3
from collections import Counter

import pytest

from vlmplan.metrics import TASK_COMPLETED, Metric, TrialValue, register_metric, unregister_metric


@pytest.fixture
def calls(monkeypatch):
    """Counts the client's calls that open a store and set an experiment up."""
    from mlflow.tracking import MlflowClient

    counted: Counter[str] = Counter()
    for name in ("__init__", "get_experiment_by_name", "create_experiment", "set_experiment_tag"):
        original = getattr(MlflowClient, name)

        def counting(*args, _original=original, _name=name, **kwargs):
            counted[_name] += 1
            return _original(*args, **kwargs)

        monkeypatch.setattr(MlflowClient, name, counting)
    return counted


@pytest.fixture
def cache_home(tmp_path, monkeypatch):
    """A cache folder of this test's own: no store template in it yet."""
    monkeypatch.setenv("VLMPLAN_CACHE_HOME", str(tmp_path / "cache-home"))
    return tmp_path / "cache-home"


def scenario_runs(uri: str) -> dict[str, int]:
    """Scenario label -> its finished trial runs, read as the analysis reads them."""
    from vlmplan.store import finished_trial_runs, open_experiment

    client, experiment_id = open_experiment(uri, "vlmplan")
    assert experiment_id is not None
    found = finished_trial_runs(client, experiment_id)
    return {runs[0].data.tags["vlmplan.label"]: len(runs) for runs in found.values()}


def test_a_second_job_in_the_process_opens_the_store_and_the_experiment_no_more(
    make_cfg, tmp_path, calls, cache_home
):
    from vlmplan.run import run_scenario

    first = make_cfg("model=oracle", "planner=ol", "trials=1")
    run_scenario(first, tmp_path / "job0")
    assert calls["__init__"] == 1 and calls["get_experiment_by_name"] == 1
    assert calls["create_experiment"] == 1
    for index, planner in enumerate(("cl_short", "cl_half"), start=1):
        run_scenario(
            make_cfg("model=oracle", f"planner={planner}", "trials=1"), tmp_path / f"j{index}"
        )
    assert calls["__init__"] == 1 and calls["get_experiment_by_name"] == 1
    assert calls["create_experiment"] == 1 and calls["set_experiment_tag"] == 0
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    assert sorted(scenario_runs(uri).values()) == [1, 1, 1]


def test_a_metric_registered_between_jobs_grows_the_view_once(
    make_cfg, tmp_path, calls, cache_home
):
    """What this process has not made sure of yet is checked again: a plug-in's metric,
    registered by a later job, adds its column to the stored view (and only then)."""
    from vlmplan.run import run_scenario
    from vlmplan.store import open_experiment
    from vlmplan.tracking import VIEW_TAG

    run_scenario(make_cfg("model=oracle", "planner=ol", "trials=1"), tmp_path / "job0")
    made = TrialValue("test_once_queries", lambda record: len(record.queries))
    register_metric(Metric("once_per_query", "per query", TASK_COMPLETED, made, proportion=False))
    try:
        for index in (1, 2):
            run_scenario(
                make_cfg("model=oracle", "planner=cl_short", "trials=1"), tmp_path / f"j{index}"
            )
    finally:
        unregister_metric("once_per_query")
    assert calls["__init__"] == 1 and calls["get_experiment_by_name"] == 2
    assert calls["set_experiment_tag"] == 1  # the grown view, by the first job that had it
    client, experiment_id = open_experiment(f"sqlite:///{tmp_path / 'mlflow.db'}", "vlmplan")
    view = client.get_experiment(experiment_id).tags[VIEW_TAG]
    assert "metrics.`once_per_query`" in view


def schema(path) -> tuple[list, list, list]:
    """A SQLite store's schema, its migration and its experiments (id, name, artifacts)."""
    with sqlite3.connect(path) as db:
        tables = sorted(db.execute("SELECT type, name, sql FROM sqlite_master").fetchall())
        version = db.execute("SELECT * FROM alembic_version").fetchall()
        experiments = db.execute(
            "SELECT experiment_id, name, lifecycle_stage FROM experiments ORDER BY 1"
        ).fetchall()
    return tables, version, experiments


def test_a_new_sqlite_store_is_a_copy_of_the_one_mlflow_made(tmp_path, monkeypatch, cache_home):
    """The first new store of a cache folder is made by MLflow's migrations, the next ones are
    copies of it: the same schema, its own Default experiment (MLflow's, made on opening it)."""
    import mlflow.store.db.utils as db_utils

    from vlmplan.store import open_client, schema_template, store_init_lock

    made: list[str] = []
    initialize = db_utils._initialize_tables
    monkeypatch.setattr(
        db_utils,
        "_initialize_tables",
        lambda engine: (made.append(str(engine.url)), initialize(engine)),
    )
    stores = [tmp_path / "a" / "mlflow.db", tmp_path / "b" / "mlflow.db"]
    for path in stores:
        path.parent.mkdir()
        uri = f"sqlite:///{path}"
        with store_init_lock(uri):
            client = open_client(uri)
        client.create_experiment("vlmplan")
    assert len(made) == 1 and made[0].endswith("a/mlflow.db")  # the second was not migrated
    assert schema_template().is_file() and schema_template().is_relative_to(cache_home)
    assert schema(stores[0]) == schema(stores[1])
    _, _, experiments = schema(stores[1])
    assert experiments == [(0, "Default", "active"), (1, "vlmplan", "active")]


def test_a_job_searches_its_recorded_trials_once_before_and_once_after_the_trials(
    make_cfg, tmp_path, monkeypatch, cache_home
):
    """The resume asks three questions of the recorded trials (code versions, done ones, the
    attempt): one search answers them; the metrics read them again once the trials are in."""
    from mlflow.tracking import MlflowClient

    from vlmplan.run import run_scenario

    searched: list[str] = []
    search = MlflowClient.search_runs

    def counting(self, experiment_ids, filter_string="", *args, **kwargs):
        searched.append(filter_string)
        return search(self, experiment_ids, filter_string, *args, **kwargs)

    monkeypatch.setattr(MlflowClient, "search_runs", counting)
    for rerun in ("false", "true"):  # the second job finds the trial and runs it again
        searched.clear()
        result = run_scenario(
            make_cfg("model=oracle", "planner=ol", "trials=1", f"rerun={rerun}"), tmp_path / rerun
        )
        assert result.metrics.n_valid == 1
        trial_searches = [f for f in searched if "'trial'" in f and "FINISHED" in f]
        assert len(trial_searches) == 2, searched
