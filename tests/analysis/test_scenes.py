"""The study's Figure 1 from the front views the trials store."""

from __future__ import annotations

from analysis import summary as summary_mod
from analysis.report import write_report
from analysis.scenes import scene_frames
from vlmplan.run import run_scenario


def test_scene_figure_shows_the_first_valid_trial_of_the_first_planner(make_cfg, tmp_path):
    cfg = make_cfg("planner=ol", "render.width=160", "render.height=120", "record.scene_views=true")
    result = run_scenario(cfg, tmp_path)
    names = set((tmp_path / "trials" / "00").iterdir())
    assert {p.name for p in names} >= {"initial_front.png", "final_front.png"}  # text-only oracle
    assert result.records[0].valid
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    summary = summary_mod.from_mlflow(uri)
    (frames,) = scene_frames(summary, uri, "vlmplan")
    assert frames.env == "cube_easy" and frames.caption == "oracle OL, trial 00"
    assert frames.start[:8] == frames.end[:8] == b"\x89PNG\r\n\x1a\n" and frames.start != frames.end
    written = {p.name for p in write_report(summary, tmp_path / "report", tracking_uri=uri)}
    assert "fig_scenes.png" in written
    # An external summary (no store, no scenario keys) has no such figure, and says so.
    assert scene_frames(summary.drop(columns=["scenario"]), uri, "vlmplan") == []
