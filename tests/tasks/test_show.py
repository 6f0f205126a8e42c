from __future__ import annotations

import subprocess
import sys

import pytest

from vlmplan.tasks import task_ids
from vlmplan.tasks.show import main


@pytest.mark.parametrize("task", task_ids())
def test_show_writes_two_views_and_state(task, tmp_path):
    assert (
        main(
            [
                "--task",
                task,
                "--trial",
                "4",
                "--out",
                str(tmp_path),
                "--width",
                "160",
                "--height",
                "120",
            ]
        )
        == 0
    )
    stem = tmp_path / f"{task}_04"
    for suffix in ("_front.png", "_top.png"):
        assert (tmp_path / f"{task}_04{suffix}").read_bytes().startswith(b"\x89PNG")
    assert (
        "The current state of the environment is:"
        in (tmp_path / f"{task}_04_state.txt").read_text()
    )
    assert stem.parent == tmp_path


def test_show_command_line_reports_bad_input(tmp_path):
    run = subprocess.run(
        [sys.executable, "-m", "vlmplan.tasks.show", "--env", "cube_eazy", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 2
    assert "cube_easy" in run.stderr and "cube_eazy" in run.stderr
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlmplan.tasks.show",
            "--env",
            "cube_easy",
            "--trial",
            "77",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 2 and "0 to 49" in run.stderr
