"""Start-up of a job for a model behind an API: from the command to the first request its
server receives, and the whole command, for a 1-trial OL job against an instant local server
(bench/apiserver.py's, answering an empty plan).

    python bench/startup.py                                   # this checkout, once
    python bench/startup.py --code /tmp/old . --rounds 3      # two checkouts, alternating

Each run is a fresh temporary folder (no cache, a new ``mlflow.db``); ``--code DIR`` runs the
``vlmplan`` of that checkout (it goes first on ``PYTHONPATH``). Prints one JSON object per run
(``{"code", "first_request_s", "wall_s"}``) and the medians per checkout.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from apiserver import AnswerServer  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def command(url: str) -> list[str]:
    return [
        sys.executable, "-m", "vlmplan", "env=cube_easy", "planner=ol", "model=litellm",
        "model.name=openai/x", f"model.api_base={url}/v1", "trials=1",
    ]  # fmt: skip


def run_once(code: Path) -> dict[str, float | str]:
    """One command against a fresh server, from a fresh folder, with ``code``'s vlmplan."""
    env = dict(os.environ, OPENAI_API_KEY="sk-bench", PYTHONPATH=str(code.resolve()))
    with AnswerServer({}, delay=0.0) as server, tempfile.TemporaryDirectory() as tmp:
        start = time.time()
        done = subprocess.run(command(server.url), cwd=tmp, env=env, capture_output=True)
        wall = time.time() - start
        if done.returncode != 0 or server.first_at is None:
            sys.exit(f"{code}: exit {done.returncode}\n{done.stderr.decode()[-2000:]}")
        first = server.first_at - start
    return {"code": str(code), "first_request_s": round(first, 3), "wall_s": round(wall, 3)}


def imported_from(code: Path) -> str:
    """Where ``vlmplan`` is imported from with ``code`` first on the path."""
    env = dict(os.environ, PYTHONPATH=str(code.resolve()))
    out = subprocess.run(
        [sys.executable, "-c", "import vlmplan; print(vlmplan.__file__)"],
        env=env, cwd=tempfile.gettempdir(), capture_output=True, text=True, check=True,
    )  # fmt: skip
    return out.stdout.strip()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--code", type=Path, nargs="+", default=[ROOT], help="checkouts")
    parser.add_argument("--rounds", type=int, default=1)
    args = parser.parse_args()
    for code in args.code:
        print(f"{code}: vlmplan from {imported_from(code)}", file=sys.stderr)
    runs = []
    for _ in range(args.rounds):
        for code in args.code:  # alternating: the machine's phases hit every checkout alike
            runs.append(run_once(code))
            print(json.dumps(runs[-1]), flush=True)
    for code in args.code:
        mine = [r for r in runs if r["code"] == str(code)]
        medians = {
            k: statistics.median(float(r[k]) for r in mine) for k in ("first_request_s", "wall_s")
        }
        print(json.dumps({"code": str(code), "median": medians, "runs": len(mine)}), flush=True)


if __name__ == "__main__":
    main()
