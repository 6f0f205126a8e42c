"""Two jobs started together never share a folder's files (issue #25, item 1): the default run
and sweep folders are each process's own; a folder both are given is used by one, the other
writing into a fresh folder inside it; each trial run uploads exactly the files its job wrote.

The processes wait on a barrier after their imports, then run together. Both read one fixed
clock through Hydra's ``${now:...}`` (its ``datetime``, replaced before the run), so they
resolve the same second, as two jobs started together by a script do. (With the real clock, the
second could turn between the two on a loaded machine.)
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_tracking import by_kind, runs

# Imports first, then the barrier (a file appearing), then ``python -m vlmplan``.
BARRIER = """
import os, runpy, sys, time
import datetime, hydra, hydra.core.utils, vlmplan.config, vlmplan.run
class Clock(datetime.datetime):  # the same second in both processes
    @classmethod
    def now(cls, tz=None):
        return cls(2026, 12, 21, 12, 0, 0, tzinfo=tz)
hydra.core.utils.datetime = Clock
go, sys.argv = sys.argv[1], ["vlmplan", *sys.argv[2:]]
open(f"{go}.ready.{os.getpid()}", "w").close()
while not os.path.exists(go):
    time.sleep(0.001)
runpy.run_module("vlmplan", run_name="__main__", alter_sys=True)
"""
ORACLE = ["model=oracle"]
NOISY = ["model=noisy_oracle", "model.swap_prob=1.0"]  # every plan wrong: GAR 0


def released_together(work: Path, jobs: list[list[str]]) -> list[subprocess.CompletedProcess]:
    """Start ``python -m vlmplan`` with each job's overrides, let them go at once, wait."""
    go = work / "go"
    common = [
        "env=cube_easy",
        "planner=ol",
        "trials=2",
        f"tracking.uri=sqlite:///{work / 'mlflow.db'}",
        f"cache.dir={work / 'cache'}",
    ]
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", BARRIER, str(go), *common, *job],
            cwd=work,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for job in jobs
    ]
    deadline = time.monotonic() + 300
    while len(list(work.glob("go.ready.*"))) < len(procs):  # every one past its imports
        assert time.monotonic() < deadline, "the jobs did not get past their imports"
        time.sleep(0.05)
    go.touch()
    done = []
    for proc in procs:
        out, err = proc.communicate(timeout=600)
        done.append(subprocess.CompletedProcess(proc.args, proc.returncode, out, err))
    return done


def records_dir(run: subprocess.CompletedProcess) -> Path:
    match = re.search(r"^records: (\S+) \(", run.stdout, re.MULTILINE)
    assert match, run.stdout + run.stderr[-2000:]
    return Path(match.group(1))


def check_uploads(work: Path, folders: dict[str, Path]) -> None:
    """Each trial run's artifacts are exactly its job's files for that trial, and its
    ``trial.json`` is the record of its own scenario, with the goal its metric says."""
    client, all_runs = runs(f"sqlite:///{work / 'mlflow.db'}")
    trials = by_kind(all_runs, "trial")
    assert len(trials) == 4 and all(t.info.status == "FINISHED" for t in trials)
    for t in trials:
        label, index = t.data.tags["vlmplan.label"], int(t.data.tags["vlmplan.trial"])
        own = folders[label] / f"{index:02d}"
        stored = {a.path for a in client.list_artifacts(t.info.run_id)}
        assert stored == {p.name for p in own.iterdir() if not p.name.startswith(".")}
        path = client.download_artifacts(t.info.run_id, "trial.json", str(work / t.info.run_id))
        record = json.loads(Path(path).read_text())
        assert record == json.loads((own / "trial.json").read_text())
        assert record["scenario"] == t.data.tags["vlmplan.scenario"]
        assert float(record["metrics"]["goal_achieved"]) == t.data.metrics["goal_achieved"]
    scenarios = {s.data.tags["vlmplan.label"]: s for s in by_kind(all_runs, "scenario")}
    assert scenarios["cube_easy/oracle/OL"].data.metrics["GAR"] == 1.0
    assert scenarios["cube_easy/noisy_oracle[swap_prob=1.0]/OL"].data.metrics["GAR"] == 0.0


@pytest.mark.slow
def test_two_jobs_released_together_into_the_default_folders_keep_their_own(tmp_path):
    oracle, noisy = released_together(tmp_path, [ORACLE, NOISY])
    assert oracle.returncode == noisy.returncode == 0, oracle.stderr[-3000:] + noisy.stderr[-3000:]
    folders = {
        "cube_easy/oracle/OL": records_dir(oracle),
        "cube_easy/noisy_oracle[swap_prob=1.0]/OL": records_dir(noisy),
    }
    a, b = folders.values()
    assert a.parent != b.parent and a.parent.parent == b.parent.parent  # one per process
    assert re.fullmatch(r"\d\d-\d\d-\d\d_\d+", a.parent.name)  # the time, then the process id
    # the same second (the fixed clock), which alone named the folder before
    assert a.parent.name.split("_")[0] == b.parent.name.split("_")[0] == "12-00-00", (a, b)
    check_uploads(tmp_path, folders)


@pytest.mark.slow
def test_two_jobs_given_the_same_folder_write_apart_and_upload_their_own(tmp_path):
    shared = tmp_path / "shared"
    oracle, noisy = released_together(
        tmp_path, [[*ORACLE, f"hydra.run.dir={shared}"], [*NOISY, f"hydra.run.dir={shared}"]]
    )
    assert oracle.returncode == noisy.returncode == 0, oracle.stderr[-3000:] + noisy.stderr[-3000:]
    folders = {
        "cube_easy/oracle/OL": records_dir(oracle),
        "cube_easy/noisy_oracle[swap_prob=1.0]/OL": records_dir(noisy),
    }
    got = sorted(str(p.parent.relative_to(shared)) for p in folders.values())
    assert got[0] == "." and re.fullmatch(r"job-\d+-\w+", got[1]), got  # the given one, a fresh one
    assert "is in use by another job" in oracle.stderr + noisy.stderr
    check_uploads(tmp_path, folders)


def test_sweep_job_folders_are_named_by_the_model_label(tmp_path):
    """Two models that differ in a setting never share a sweep's job folder name."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from tests.conftest import CONF_DIR

    names = []
    for model in (NOISY, ["model=noisy_oracle", "model.swap_prob=0.5"], ["model=oracle"]):
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            cfg = compose("config", overrides=model, return_hydra_config=True)
        OmegaConf.update(cfg, "hydra.job.num", 0, force_add=True)
        names.append(str(OmegaConf.select(cfg, "hydra.sweep.subdir")))
    assert names[0] != names[1] and names[0].startswith("0_cube_easy_noisy_oracle-swap_prob=1.0-")
    assert names[2] == "0_cube_easy_oracle_cl_short"
    assert str(os.getpid()) in str(OmegaConf.select(cfg, "hydra.sweep.dir"))


def test_a_later_job_of_another_scenario_in_a_given_folder_leaves_its_records(
    make_cfg, tmp_path, caplog
):
    """One job after another into one folder (``hydra.run.dir``): a job of another scenario,
    or of the same scenario in another store, writes into a folder inside it and deletes or
    replaces none of the first's files; a rerun writes where its scenario wrote before."""
    from vlmplan.run import run_scenario

    def files(folder: Path) -> dict[Path, bytes]:
        return {
            p: p.read_bytes() for p in folder.rglob("*") if p.is_file() and ".vlmplan" not in p.name
        }

    shared = tmp_path / "shared"
    oracle = ("env=cube_easy", "planner=ol", *ORACLE)
    first = run_scenario(make_cfg(*oracle), shared)
    assert first.out_dir == shared
    before = files(shared)
    assert any(p.name == "trial.json" for p in before)
    second = run_scenario(make_cfg("env=cube_easy", "planner=ol", "trials=1", *NOISY), shared)
    assert second.out_dir.parent == shared and re.fullmatch(r"job-\d+-\w+", second.out_dir.name)
    assert "holds the records of another scenario or store" in caplog.text
    other_store = f"tracking.uri=sqlite:///{tmp_path / 'other.db'}"
    third = run_scenario(make_cfg(*oracle, other_store), shared)
    assert third.out_dir.parent == shared and third.out_dir != second.out_dir
    assert {p: p.read_bytes() for p in before} == before  # every file of the first as it was
    # reruns write where their scenario wrote: the given folder, the same job-* folder
    assert run_scenario(make_cfg(*oracle, "rerun=true"), shared).out_dir == shared
    # the claim file deleted: scenario.json names the scenario and store; a rerun writes it anew
    (shared / ".vlmplan-scenario").unlink()
    assert run_scenario(make_cfg(*oracle, other_store), shared).out_dir == third.out_dir
    assert run_scenario(make_cfg(*oracle), shared).out_dir == shared
    assert (shared / ".vlmplan-scenario").read_text().startswith(first_key(make_cfg(*oracle)))
    again = run_scenario(make_cfg("env=cube_easy", "planner=ol", "trials=1", *NOISY), shared)
    assert again.out_dir == second.out_dir


def test_records_from_before_claims_and_an_unreadable_claim_are_left_alone(make_cfg, tmp_path):
    """A folder whose records predate the claim file is its scenario.json's scenario's; one
    whose claim cannot be read (not UTF-8, a folder) is nobody's: a job writes beside it."""
    from vlmplan.jobdir import SCENARIO_NAME
    from vlmplan.run import run_scenario

    oracle = make_cfg("env=cube_easy", "planner=ol", "trials=1", *ORACLE)
    old = tmp_path / "old"
    run_scenario(oracle, old)
    (old / SCENARIO_NAME).unlink()  # as a version before the claims left it
    assert run_scenario(oracle, old).out_dir == old
    cl_short = make_cfg("env=cube_easy", "planner=cl_short", "trials=1", *ORACLE)
    assert run_scenario(cl_short, old).out_dir.parent == old
    for name, spoil in (("bytes", lambda p: p.write_bytes(b"\xff\xfe")), ("folder", Path.mkdir)):
        folder = tmp_path / name
        folder.mkdir()
        spoil(folder / SCENARIO_NAME)
        assert run_scenario(oracle, folder).out_dir.parent == folder
    dangling = tmp_path / "dangling"  # a claim that is a link to nowhere: no claim, replaced
    dangling.mkdir()
    (dangling / SCENARIO_NAME).symlink_to(tmp_path / "nowhere" / "x")
    assert run_scenario(oracle, dangling).out_dir == dangling
    assert not (dangling / SCENARIO_NAME).is_symlink() and not (tmp_path / "nowhere").exists()


def first_key(cfg) -> str:
    from vlmplan.scenario import scenario_of

    return scenario_of(cfg).key
