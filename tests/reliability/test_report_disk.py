"""A report that cannot be written leaves the old one as it was (issue #25, item 11): the files
go to a temporary folder inside --out and are moved into place only when all are written, the
page last; the command says why, without a traceback. A stored view that is not a readable PNG
leaves the scene figure out, named, and the rest of the report is written."""

from __future__ import annotations

import errno
import shutil
from pathlib import Path

import pandas as pd
import pytest

from analysis import summary as summary_mod
from analysis.__main__ import main

DATA = Path(__file__).resolve().parents[1] / "analysis" / "data" / "summary_small.csv"


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture
def old_report(tmp_path) -> Path:
    """A report of the small summary, with ``make report``'s summary.csv beside it."""
    out = tmp_path / "reports"
    out.mkdir()
    shutil.copy(DATA, out / "summary.csv")
    assert main(["report", "--summary", str(out / "summary.csv"), "--out", str(out)]) == 0
    assert (out / "summary.csv").read_bytes() == DATA.read_bytes()  # not the report's to remove
    return out


def test_a_report_written_over_another_keeps_what_it_did_not_write(old_report, tmp_path):
    """The new report replaces the old one's files and leaves the rest: ``make report``'s
    summary.csv, a file of the user's, no temporary folder."""
    (old_report / "notes.txt").write_text("mine")
    before = snapshot(old_report)
    assert main(["report", "--summary", str(new_summary(tmp_path)), "--out", str(old_report)]) == 0
    after = snapshot(old_report)
    assert after["summary.csv"] == DATA.read_bytes() and after["notes.txt"] == b"mine"
    assert after["index.html"] != before["index.html"]  # the new report, in place
    assert not [p for p in old_report.iterdir() if p.name.startswith(".report-")]


def new_summary(tmp_path) -> Path:
    """Another summary: other numbers and one more task, so every file would change."""
    table = pd.read_csv(DATA)
    table["GAR"] = table["GAR"].where(table["n_valid"] == 0, 1.0)
    extra = table[table["env"] == "cube_easy"].assign(env="cube_new")
    path = tmp_path / "new.csv"
    pd.concat([table, extra]).to_csv(path, index=False)
    return path


def full_disk(monkeypatch, when) -> None:
    """Every write of the report for which ``when(name)`` holds fails: no space left."""
    import vlmplan.records

    original = vlmplan.records.write_atomic

    def write_atomic(path, text):
        if when(Path(path).name):
            raise OSError(errno.ENOSPC, "No space left on device")
        original(path, text)

    monkeypatch.setattr(vlmplan.records, "write_atomic", write_atomic)


@pytest.mark.parametrize(
    "failing",
    [
        pytest.param(lambda name: name == "index.html", id="the-page-last"),
        pytest.param(lambda name: name.startswith("observations"), id="observations"),
        pytest.param(lambda name: name.endswith(".md"), id="the-first-tables"),
    ],
)
def test_a_full_disk_leaves_the_old_report_as_it_was(old_report, tmp_path, monkeypatch, capsys,
                                                     failing):  # fmt: skip
    before = snapshot(old_report)
    full_disk(monkeypatch, failing)
    capsys.readouterr()
    code = main(["report", "--summary", str(new_summary(tmp_path)), "--out", str(old_report)])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err
    assert f"could not write the report to {old_report}: No space left on device" in err
    assert "the report there is as it was" in err
    assert snapshot(old_report) == before  # summary.csv too; nothing new, half-written or temp


def test_a_figure_that_cannot_be_saved_is_a_full_disk_too(old_report, tmp_path, monkeypatch,
                                                          capsys):  # fmt: skip
    from matplotlib.figure import Figure

    def savefig(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    before = snapshot(old_report)
    monkeypatch.setattr(Figure, "savefig", savefig)
    code = main(["report", "--summary", str(new_summary(tmp_path)), "--out", str(old_report)])
    assert code == 1 and "No space left on device" in capsys.readouterr().err
    assert snapshot(old_report) == before


def test_a_truncated_view_leaves_the_scene_figure_out_named(make_cfg, tmp_path, caplog):
    from mlflow.tracking import MlflowClient
    from mlflow.utils.file_utils import local_file_uri_to_path

    from analysis.report import write_report
    from vlmplan.run import run_scenario

    cfg = make_cfg("planner=ol", "trials=1", "render.width=160", "render.height=120",
                   "record.scene_views=true")  # fmt: skip
    result = run_scenario(cfg, tmp_path / "job")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    (trial,) = [r for r in client.search_runs(["1"]) if r.data.tags["vlmplan.kind"] == "trial"]
    stored = Path(client.download_artifacts(trial.info.run_id, "final_front.png"))
    artifact = Path(local_file_uri_to_path(trial.info.artifact_uri)) / "final_front.png"
    assert artifact.read_bytes() == stored.read_bytes()
    artifact.write_bytes(stored.read_bytes()[:300])  # cut short, as a crashed upload leaves it
    summary = summary_mod.from_mlflow(uri)
    written = {p.name for p in write_report(summary, tmp_path / "report", tracking_uri=uri)}
    assert "fig_scenes.png" not in written and {"index.html", "fig_cl_vs_ol.png"} <= written
    note = (
        f"fig_scenes.png is left out: the artifact final_front.png of trial run {trial.info.run_id}"
    )
    assert note in (tmp_path / "report" / "index.html").read_text()
    assert note in caplog.text and result.records[0].valid
