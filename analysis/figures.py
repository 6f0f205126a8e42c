"""The study's three figures: GAR as bars (with Wilson 95% intervals) and TCR as a dotted line,
one panel per scenario (rows: models, columns: task environments).

1. ``fig_cl_vs_ol.png``: OL against CL-F.
2. ``fig_horizon.png``: CL-S, CL-H and CL-F.
3. ``fig_warm_start.png``: CL-S, CL-S-NWS, CL-H and CL-H-NWS.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from analysis.observations import cell
from analysis.stats import wilson_interval

FIGURES = {
    "fig_cl_vs_ol": ("Closed loop against open loop", ("OL", "CL-F")),
    "fig_horizon": ("Control horizon", ("CL-S", "CL-H", "CL-F")),
    "fig_warm_start": ("Warm start", ("CL-S", "CL-S-NWS", "CL-H", "CL-H-NWS")),
}
COLOURS = {
    "OL": "#9e9e9e",
    "CL-F": "#1f77b4",
    "CL-H": "#2ca02c",
    "CL-S": "#d62728",
    "CL-H-NWS": "#98df8a",
    "CL-S-NWS": "#ff9896",
}


def figure(summary: pd.DataFrame, title: str, planners: Sequence[str]):
    """A matplotlib figure: a panel per scenario with the given planners' GAR and TCR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = list(summary["env"].drop_duplicates())
    models = list(summary["model"].drop_duplicates())
    fig, axes = plt.subplots(
        len(models),
        len(envs),
        figsize=(2.0 + 1.1 * len(planners) * len(envs), 0.6 + 2.3 * len(models)),
        squeeze=False,
        sharey=True,
    )
    x = list(range(len(planners)))
    for i, model in enumerate(models):
        for j, env in enumerate(envs):
            ax = axes[i][j]
            rows = summary[(summary["env"] == env) & (summary["model"] == model)]
            by_planner = {r["planner"]: r for _, r in rows.iterrows()}
            gar, lo, hi, tcr = [], [], [], []
            for label in planners:
                row = by_planner.get(label)
                p = cell(row, "GAR").proportion if row is not None else None
                t = cell(row, "TCR").proportion if row is not None else None
                ci = wilson_interval(p) if p is not None else None
                rate = float(row["GAR"]) if p is not None and row is not None else 0.0  # as given
                gar.append(rate)
                lo.append(max(0.0, rate - ci[0]) if ci else 0.0)
                hi.append(max(0.0, ci[1] - rate) if ci else 0.0)
                tcr.append(float(row["TCR"]) if t is not None and row is not None else float("nan"))
                if p is None:
                    ax.text(x[len(gar) - 1], 0.03, "n/a", ha="center", fontsize=8, color="0.4")
            ax.bar(
                x,
                gar,
                yerr=[lo, hi],
                color=[COLOURS.get(label, "#7f7f7f") for label in planners],
                capsize=2,
                error_kw={"elinewidth": 0.8, "ecolor": "0.3"},
                label="GAR",
            )
            ax.plot(x, tcr, linestyle=":", color="black", marker="o", markersize=4, label="TCR")
            ax.set_xticks(x, planners, fontsize=8)
            ax.set_ylim(0, 1.05)
            ax.grid(axis="y", alpha=0.3)
            if i == 0:
                ax.set_title(env, fontsize=10)
            if j == 0:
                ax.set_ylabel(f"{model}\nrate", fontsize=9)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles[::-1], labels[::-1], loc="upper right", fontsize=8, frameon=False)
    fig.suptitle(f"{title}: GAR (bars, 95% Wilson intervals) and TCR (dotted)", fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    return fig


def write_figures(summary: pd.DataFrame, out: Path) -> list[Path]:
    import matplotlib.pyplot as plt

    written = []
    out.mkdir(parents=True, exist_ok=True)
    for name, (title, planners) in FIGURES.items():
        fig = figure(summary, title, planners)
        path = out / f"{name}.png"
        fig.savefig(path, dpi=120, metadata={"Software": None})
        plt.close(fig)
        written.append(path)
    return written
