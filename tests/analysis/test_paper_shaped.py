"""A summary shaped like the study's own tables: 50 trials per scenario, some with fewer valid
trials, CFP given over all 50, no correction counts. Counts worked out by hand below."""

from __future__ import annotations

import pandas as pd

from analysis import summary as summary_mod
from analysis.observations import observations
from analysis.report import write_report

# Model A, CL-F: 42 valid trials of 50 (8 invalid). GAR 21/42 = 0.5. CFP is over all 50 trials
# (the study's denominator): 30/50 = 0.6. OL: 50 valid, CFP 20/50 = 0.4.
#   CFP on 50:  30/50 vs 20/50, pooled 0.5, se = sqrt(0.25 * 2/50) = 0.1, z = 2.00, p = 0.0455
#               -> CL-F better, significantly.
#   CFP on n_valid (the old denominator): round(0.6 * 42) = 25 of 42 vs 20/50, z = 1.87,
#               p = 0.062 -> better, not significantly. The count differs: 1 vs 0.
# Model B: both planners 45 valid (5 invalid); NCR 0.012 of CL-F has no count: round(0.012 x 45)
# = 1 of 45 = 0.022 if recomputed; the report must print 0.012.
ROWS = [
    ("cube_easy", "A", "OL", 0.4, 0.3, 0.4, None, None, 50, 0),
    ("cube_easy", "A", "CL-F", 0.5, 0.4, 0.6, 0.25, 0.05, 42, 8),
    ("cube_easy", "B", "OL", 0.6, 0.5, 0.5, None, None, 45, 5),
    ("cube_easy", "B", "CL-F", 0.6, 0.5, 0.5, 0.2, 0.012, 45, 5),
]
COLUMNS = ["env", "model", "planner", "GAR", "TCR", "CFP", "PCR", "NCR", "n_valid", "n_invalid"]


def paper_summary(tmp_path) -> pd.DataFrame:
    path = tmp_path / "paper.csv"
    pd.DataFrame(ROWS, columns=COLUMNS).to_csv(path, index=False)
    return summary_mod.read(path)


def test_cfp_is_tested_over_every_trial_as_the_study_counts_it(tmp_path):
    summary = paper_summary(tmp_path)
    assert summary["cfp_n"].tolist() == [50, 50, 50, 50]  # n_valid + n_invalid
    obs = {(o["question"], o["metric"]): o for o in observations(summary)}
    cfp = obs["cl_vs_ol", "CFP"]
    (a,) = [t for t in cfp["tests"] if t["model"] == "A"]
    assert (a["a_successes"], a["a_nobs"], a["b_successes"], a["b_nobs"]) == (30, 50, 20, 50)
    assert abs(a["z"] - 2.0) < 1e-9 and a["significant"]
    assert (cfp["a_better"], cfp["a_better_significant"], cfp["ties"]) == (1, 1, 1)
    gar = obs["cl_vs_ol", "GAR"]
    (a,) = [t for t in gar["tests"] if t["model"] == "A"]
    assert (a["a_successes"], a["a_nobs"]) == (21, 42)  # GAR stays over the valid trials

    # The old denominator would have counted it differently (the reason for the change).
    valid_only = summary.assign(cfp_n=summary["n_valid"])
    old = {(o["question"], o["metric"]): o for o in observations(valid_only)}
    assert old["cl_vs_ol", "CFP"]["a_better_significant"] == 0


def test_the_report_shows_an_external_summarys_rates_as_given(tmp_path):
    write_report(paper_summary(tmp_path), tmp_path / "report")
    table = pd.read_csv(tmp_path / "report" / "table_cube_easy.csv", dtype=str)
    b = table[(table["model"] == "B") & (table["planner"] == "CL-F")].iloc[0]
    assert (b["NCR"], b["CFP"]) == ("0.012", "0.500")
    md = (tmp_path / "report" / "table_cube_easy.md").read_text(encoding="utf-8")
    assert "0.012 [" in md and "0.022" not in md
    assert "use counts derived as round(rate × # valid)" in md
    tex = (tmp_path / "report" / "table_cube_easy.tex").read_text(encoding="utf-8")
    assert "0.012" in tex
