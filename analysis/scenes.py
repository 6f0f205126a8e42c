"""The study's Figure 1: each task's scene at the start and at the end of one trial, from the
front views the trials store (``q00_front.png`` or ``initial_front.png``, and
``final_front.png``). The trial shown is the first valid one of the first planner, in the
summary's order, that has one; only a summary made from a store can name it."""

from __future__ import annotations

import io
import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from analysis.summary import envs_in_order
from vlmplan.store import store_exists

log = logging.getLogger(__name__)
START_VIEWS = ("q00_front.png", "initial_front.png")
END_VIEW = "final_front.png"


@dataclass(frozen=True)
class SceneFrames:
    env: str
    caption: str  # which trial: "<model> <planner>, trial 03"
    start: bytes
    end: bytes


def scene_frames(summary: pd.DataFrame, tracking_uri: str, experiment: str) -> list[SceneFrames]:
    """One pair of views per task of the summary, where the store has them."""
    if "scenario" not in summary.columns or not store_exists(tracking_uri):
        return []
    from vlmplan.store import KIND, SCENARIO, TRIAL, VALID, open_experiment, search_all_runs

    client, experiment_id = open_experiment(tracking_uri, experiment)
    if experiment_id is None:
        return []
    envs = envs_in_order(summary["env"])
    envs += sorted(set(summary["env"]) - set(envs))
    found = []
    with tempfile.TemporaryDirectory() as tmp:
        for env in envs:
            for _, row in summary[summary["env"] == env].iterrows():
                if not isinstance(row["scenario"], str) or not row["scenario"]:
                    continue
                runs = search_all_runs(
                    client,
                    experiment_id,
                    f"tags.`{KIND}` = 'trial' and tags.`{SCENARIO}` = '{row['scenario']}' "
                    f"and tags.`{VALID}` = 'true' and attributes.status = 'FINISHED'",
                )
                runs.sort(key=lambda r: (int(r.data.tags[TRIAL]), -r.info.start_time))
                frames = _views(client, runs[0], Path(tmp)) if runs else None
                if frames is not None:
                    trial = int(runs[0].data.tags[TRIAL])
                    caption = f"{row['model']} {row['planner']}, trial {trial:02d}"
                    found.append(SceneFrames(env, caption, *frames))
                    break
    return found


def _views(client, run, tmp: Path) -> tuple[bytes, bytes] | None:
    names = {a.path for a in client.list_artifacts(run.info.run_id)}
    start = next((n for n in START_VIEWS if n in names), None)
    if start is None or END_VIEW not in names:
        return None
    paths = [client.download_artifacts(run.info.run_id, n, str(tmp)) for n in (start, END_VIEW)]
    return Path(paths[0]).read_bytes(), Path(paths[1]).read_bytes()


def write_scene_figure(
    summary: pd.DataFrame, out: Path, tracking_uri: str, experiment: str
) -> list[Path]:
    """``fig_scenes.png``: a row per task, its initial and final scene; nothing (with a log
    line) for a summary whose store holds no such views (an external summary)."""
    frames = scene_frames(summary, tracking_uri, experiment)
    if not frames:
        log.info("no scene figure: no trial of the summary's scenarios stores its front views")
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from vlmplan.records import write_atomic

    fig, axes = plt.subplots(len(frames), 2, figsize=(8, 3.1 * len(frames)), squeeze=False)
    for i, f in enumerate(frames):
        for j, (png, when) in enumerate(((f.start, "initial"), (f.end, "final"))):
            ax = axes[i][j]
            ax.imshow(Image.open(io.BytesIO(png)))
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{f.env}: {when} ({f.caption})", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    path = Path(out) / "fig_scenes.png"
    write_atomic(path, buf.getvalue())
    return [path]
