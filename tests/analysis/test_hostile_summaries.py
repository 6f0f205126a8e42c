"""Summary CSVs from elsewhere are data: they never write outside --out, never reach LaTeX
unescaped, and a bad value is a one-line error naming its line and column."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from analysis import summary as summary_mod
from analysis.report import write_report

ROOT = Path(__file__).resolve().parents[2]
GOOD = {
    "env": "cube_easy", "model": "m", "planner": "OL", "GAR": 0.5, "TCR": 0.5, "CFP": 0.5,
    "PCR": "", "NCR": "", "n_valid": 50,
}  # fmt: skip


def write_csv(tmp_path, *rows) -> Path:
    path = tmp_path / "summary.csv"
    pd.DataFrame([{**GOOD, **r} for r in rows]).to_csv(path, index=False)
    return path


def test_file_names_from_data_stay_under_out_and_latex_is_escaped(tmp_path):
    hostile = ["x/../../../../escaped", "ycb_x}\\input{/etc/passwd}%", "a\nb"]
    path = write_csv(tmp_path, *({"env": e} for e in hostile))
    out = tmp_path / "out"
    written = write_report(summary_mod.read(path), out)
    assert all(out.resolve() in p.resolve().parents for p in written)
    assert not list(tmp_path.parent.glob("**/escaped*")) and not (tmp_path / "escaped.tex").exists()
    tex = "".join(p.read_text() for p in out.glob("*.tex"))
    assert "\\input{" not in tex and "\\}\\textbackslash{}input\\{/etc/passwd\\}\\%" in tex
    assert len(list(out.glob("table_*.tex"))) == 3  # one file each, no two sharing a name


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ({"env": ""}, "line 2, column env: '' is not a non-empty name"),
        ({"GAR": "high"}, "line 2, column GAR: 'high' is not a rate"),
        ({"GAR": 1.5}, "line 2, column GAR: 1.5 is not a rate"),
        ({"n_valid": 49.5}, "line 2, column n_valid: 49.5 is not a count"),
        ({"n_valid": ""}, "line 2, column n_valid: nan is not a count"),
        ({"pos": 5, "pos_possible": 3}, "line 2, column pos: 5 is not at most pos_possible (3)"),
    ],
)
def test_a_bad_value_is_one_line_naming_its_line_and_column(tmp_path, row, message):
    path = write_csv(tmp_path, row)
    with pytest.raises(summary_mod.SummaryError) as err:
        summary_mod.read(path)
    assert message in str(err.value)
    run = subprocess.run(
        [sys.executable, "-m", "analysis", "report", "--summary", str(path),
         "--out", str(tmp_path / "out")],
        cwd=ROOT, capture_output=True, text=True,
    )  # fmt: skip
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert run.stderr.strip().count("\n") == 0 and message in run.stderr
